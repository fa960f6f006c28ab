"""Scoring candidates with the geometric model, and measuring a scorer against ground truth.

:func:`score_candidates` gives, per final candidate, the six sub-scores and the total in the
``candidate_scores`` layout (scorer ``geometric``). :func:`scored_candidates` is the set the
``vlm_score`` stage scores: final candidates with no failed ``filter_results`` row (so within the
``cap``), evaluation-only generators excluded. :func:`evaluate_scorer` measures the totals on
workspaces with ground truth (``benchmarks/bench_scorer.py`` prints it).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from datagen.models.registry import evaluation_only_generators
from datagen.scoring.features import candidate_features
from datagen.scoring.labels import CRITERIA, GRADED, total_bin
from datagen.scoring.model import GeometricModel, training_set
from datagen.selection import select_sql
from datagen.sqltext import sql_list
from datagen.store import Workspace

SURVIVORS_SQL = """
SELECT c.candidate_id FROM final_candidates c
WHERE NOT list_contains({eval_only}, c.generator)
  AND c.candidate_id NOT IN (SELECT candidate_id FROM filter_results
                             WHERE candidate_id IS NOT NULL AND NOT passed)
ORDER BY c.candidate_id
"""
SELECT_ABOVE = 10  # vlm_select.total_greater_than (paper: keep the best candidate when its total > 10)


def scored_candidates(ws: Workspace) -> list[str]:
    """Ids of the candidates ``vlm_score`` scores: survivors of every filter and the cap, real generators."""
    sql = SURVIVORS_SQL.format(eval_only=sql_list(sorted(evaluation_only_generators())))
    return ws.query(sql)["candidate_id"].to_pylist()


def score_candidates(ws: Workspace, candidate_ids: list[str] | None = None,
                     model: GeometricModel | None = None) -> list[dict[str, Any]]:
    """One dict per candidate (ordered by id): annotation_id, candidate_id, scorer, model,
    prompt_version (None), the six sub-scores, total and reply (JSON: expected sub-scores, the
    model's data hash). ``candidate_ids`` None: every final candidate."""
    model = model or GeometricModel.load()
    t, feats = candidate_features(ws, candidate_ids)
    gens = np.asarray(t["generator"].to_pylist(), dtype=object)
    pred = model.predict(feats, gens)
    anns = t["annotation_id"].to_pylist()
    out = []
    for k, cid in enumerate(t["candidate_id"].to_pylist()):
        reply = {"expected": {c: round(float(pred[f"expected_{c}"][k]), 4) for c in GRADED},
                 "expected_total": round(float(pred["expected_total"][k]), 4), "data_hash": model.data_hash}
        out.append({"annotation_id": anns[k], "candidate_id": cid, "scorer": "geometric", "model": model.name,
                    "prompt_version": None, **{c: int(pred[c][k]) for c in CRITERIA},
                    "total": int(pred["total"][k]), "reply": json.dumps(reply, sort_keys=True)})
    return out


def _auc(score: np.ndarray, positive: np.ndarray) -> float | None:
    """ROC AUC of ``score`` for ``positive`` (Mann-Whitney, ties count half); None with one class."""
    from scipy.stats import rankdata

    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 3:
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def evaluate_scorer(workspaces: list[Workspace], model: GeometricModel | None = None,
                    threshold: int = SELECT_ABOVE) -> dict[str, Any]:
    """The scorer's totals against ground truth over the scored candidates of ``workspaces``.

    - ``auc_iou50``: ROC AUC of the total for "3D IoU >= 0.5" (and of the expected total);
    - ``spearman``: Spearman's rho between total and IoU;
    - ``selection``: per annotation the highest total (ties: generator priority, then loss, as
      ``vlm_select``), kept when > ``threshold``: the share of annotations selected and the median IoU
      of the kept boxes, beside
      the policy selection (the ``select`` stage's query) over the same annotations;
    - ``rejection_by_bin``: share with IoU < 0.25 per total bin (<7, 7, 8, 9, 10, 11) and counts.
    """
    model = model or GeometricModel.load()
    data = training_set(workspaces)
    keep = np.zeros(len(data.candidate_id), bool)
    policy: dict[str, str] = {}
    for ws in workspaces:
        scored = set(scored_candidates(ws))
        prefix = f"{ws.root}#"
        keep |= np.array([str(a).startswith(prefix) and c in scored
                          for a, c in zip(data.annotation_id, data.candidate_id, strict=True)])
        # The policy selection computed afresh (the select stage's own query), whatever tables hold it.
        for r in ws.query(select_sql(ws.config()["select"])).to_pylist():
            policy[prefix + r["annotation_id"]] = r["candidate_id"]
    feats = {k: v[keep] for k, v in data.X_feats.items()}
    pred = model.predict(feats, data.generators[keep])
    iou, ann = data.iou[keep], data.annotation_id[keep]
    total, exp_total = pred["total"], pred["expected_total"]
    # vlm_select's order: the highest total, then select.generator_priority, then the lowest loss.
    priority = list(workspaces[0].config()["select"].generator_priority)
    gens = data.generators[keep]
    prio = np.array([priority.index(g) if g in priority else len(priority) for g in gens])
    by_ann: dict[str, int] = {}
    for k in np.lexsort((data.candidate_id[keep].astype(str), feats["log_loss"], gens.astype(str), prio, -total,
                         ann.astype(str))):
        by_ann.setdefault(str(ann[k]), int(k))
    n_ann = len(set(policy) | set(by_ann))
    chosen = [k for k in by_ann.values() if total[k] > threshold]
    iou_of = {(str(a), str(c)): float(v) for a, c, v in zip(data.annotation_id, data.candidate_id, data.iou,
                                                             strict=True)}
    pol = [iou_of[(a, c)] for a, c in policy.items() if c is not None and (a, c) in iou_of]
    bins = total_bin(total)
    rej = {}
    for b in ("<7", "7", "8", "9", "10", "11"):
        m = bins == b
        rej[b] = {"n": int(m.sum()), "rejection": float(np.mean(iou[m] < 0.25)) if m.any() else None}
    pos = iou >= 0.5
    return {
        "n_candidates": int(len(iou)), "n_annotations": int(n_ann), "model": model.name,
        "auc_iou50": _auc(total.astype(float), pos), "auc_iou50_expected": _auc(exp_total, pos),
        "spearman": _spearman(total, iou), "spearman_expected": _spearman(exp_total, iou),
        "share_iou50": float(pos.mean()) if len(pos) else None,
        "selection": {
            "geometric": {"selected": len(chosen), "share": len(chosen) / n_ann if n_ann else None,
                          "median_iou": float(np.median(iou[chosen])) if chosen else None},
            "policy": {"selected": len(pol), "share": len(pol) / n_ann if n_ann else None,
                       "median_iou": float(np.median(pol)) if pol else None},
        },
        "rejection_by_bin": rej,
        "total_counts": {str(k): int((total == k).sum()) for k in range(12)},
    }
