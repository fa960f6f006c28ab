"""`datagen stats --validation`: the paper's pipeline-validation table from the accepted human judgements.

Read from ``selections_human`` (one accepted judgement per annotation), the ``tasks`` that were shown
(which generator each letter was), ``candidate_scores`` (the scorer's criteria, when the workspace has
them) and ``batch_reviews``:

- per generator: its share of the accepted selections with a chosen candidate, and the human
  rejection rate: the share of those rated ``unacceptable_3d`` / ``unacceptable_2d`` (paper: SAM-3D
  40.4% / 17.3%, RANSAC-PCA 28.2% / 12.5%, DetAny3D 14.5% / 42.9%, LabelAny3D 13.0% / 21.3%, 3D-MOOD
  3.8% / 25.7%);
- the scorer's total of the chosen candidate against rejection: bins < 7, 7, 8, 9, 10, 11 with n and
  the rejection rate, Spearman's rho (total vs accepted), the AUC of the total separating accepted from
  rejected, the point-biserial r (Pearson of total and the accepted 0/1), the AUC of each criterion; and
  the scorer's top-2 coverage: the share of tasks whose human-chosen candidate is among the scorer's two
  best-scored candidates of that task (paper: 73.4%);
- batch pass rates per split: main batches accepted / reviewed, screening qualified / reviewed.

Scores come from the ``vlm`` scorer when any candidate has one, else ``geometric``; without
``candidate_scores`` rows the score part says so and is empty.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np

from datagen.store import Workspace

CRITERIA = ("category", "scale", "translation", "shape", "rotation", "tilt")
SCORE_BINS = ("<7", "7", "8", "9", "10", "11")

CHOSEN_SQL = """
SELECT h.annotation_id, h.candidate_id, h.quality, h.task_id, h.batch_id, t.split,
       list_filter(t.candidates, lambda c: c.candidate_id = h.candidate_id)[1].generator AS generator,
       CAST(h.quality LIKE 'unacceptable%' AS INTEGER) AS rejected
FROM selections_human h JOIN tasks t USING (task_id)
"""


def auc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Probability that a positive outranks a negative (ties count half): the Mann-Whitney AUC; None when
    one class is empty. scores (N,), positive (N,) bool."""
    from scipy.stats import rankdata

    s = np.asarray(scores, float)
    p = np.asarray(positive, bool)
    n1, n0 = int(p.sum()), int((~p).sum())
    if n1 == 0 or n0 == 0:
        return None
    r = rankdata(s)
    return float((r[p].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _score_bin(total: int) -> str:
    return "<7" if total < 7 else str(int(total))


def validation_stats(ws: Workspace) -> dict[str, Any]:
    """Every figure of the module docstring, as lists of row dicts (and a few scalars)."""
    from scipy.stats import pearsonr, spearmanr

    con = ws.connect()
    try:
        chosen = con.sql(CHOSEN_SQL + " ORDER BY h.annotation_id").to_arrow_table().to_pylist()
        scorer = con.execute("SELECT CASE WHEN count(*) FILTER (WHERE scorer = 'vlm') > 0 THEN 'vlm' "
                             "WHEN count(*) > 0 THEN 'geometric' END FROM candidate_scores").fetchall()[0][0]
        scores: dict[str, dict] = {}
        shown: dict[str, list[str]] = {}
        if scorer is not None:
            for r in con.execute(f"SELECT candidate_id, total, {', '.join(CRITERIA)} FROM candidate_scores "
                                 "WHERE scorer = ?", [scorer]).fetchall():
                scores[r[0]] = {"total": r[1], **dict(zip(CRITERIA, r[2:], strict=True))}
            for tid, ids in con.execute("SELECT task_id, list_transform(candidates, lambda c: c.candidate_id) FROM "
                                        "tasks WHERE task_id IN (SELECT task_id FROM selections_human)").fetchall():
                shown[tid] = ids
        passes = con.sql("""
SELECT b.kind, coalesce(tb.split, '?') AS split, count(*) AS reviewed,
       count(*) FILTER (WHERE b.verdict IN ('accepted', 'qualified')) AS passed
FROM batch_reviews b LEFT JOIN task_batches tb USING (batch_id) GROUP BY 1, 2 ORDER BY 1, 2
""").to_arrow_table().to_pylist()
    finally:
        con.close()

    with_box = [c for c in chosen if c["candidate_id"] is not None]
    n_box = len(with_box)
    gens: dict[str, list[int]] = {}
    for c in with_box:
        gens.setdefault(c["generator"] or "?", []).append(c["rejected"])
    generators = sorted(({"generator": g, "n": len(v), "share": len(v) / n_box, "rejection_rate": sum(v) / len(v)}
                         for g, v in gens.items()), key=lambda r: -r["n"])

    scored = [c for c in with_box if c["candidate_id"] in scores]
    out: dict[str, Any] = {"n_accepted": len(chosen), "n_with_box": n_box,
                           "n_none_acceptable": len(chosen) - n_box, "generators": generators,
                           "scorer": scorer, "n_scored": len(scored), "batch_pass_rates": [
                               {**p, "pass_rate": p["passed"] / p["reviewed"] if p["reviewed"] else None}
                               for p in passes]}
    bins = []
    if scored:
        tot = np.array([scores[c["candidate_id"]]["total"] for c in scored], float)
        rej = np.array([c["rejected"] for c in scored], int)
        for b in SCORE_BINS:
            m = np.array([_score_bin(t) == b for t in tot])
            bins.append({"score": b, "n": int(m.sum()), "rejection_rate": float(rej[m].mean()) if m.any() else None})
        acc = 1 - rej
        varied = tot.std() > 0 and acc.std() > 0
        out["spearman_rho"] = float(spearmanr(tot, acc).statistic) if varied else None
        out["point_biserial_r"] = float(pearsonr(tot, acc).statistic) if varied else None
        out["auc"] = auc(tot, acc.astype(bool))
        out["criterion_auc"] = [{"criterion": k, "auc": auc(np.array([scores[c["candidate_id"]][k] for c in scored],
                                                                     float), acc.astype(bool))} for k in CRITERIA]
        hits = n_top2 = 0
        for c in scored:
            ids = [i for i in shown.get(c["task_id"], []) if i in scores]
            if len(ids) < 1:
                continue
            ranked = sorted(ids, key=lambda i: (-scores[i]["total"], i))
            n_top2 += 1
            hits += c["candidate_id"] in ranked[:2]
        out["top2_coverage"] = hits / n_top2 if n_top2 else None
        out["n_top2_tasks"] = n_top2
    out["score_bins"] = bins
    return out


def format_validation(v: dict[str, Any]) -> list[str]:
    """The figures as aligned text lines."""
    lines = [f"{v['n_accepted']} accepted human judgements ({v['n_with_box']} with a chosen box, "
             f"{v['n_none_acceptable']} none acceptable)", "", f"{'generator':<16} {'n':>6} {'share':>8} "
             f"{'rejected':>9}"]
    for g in v["generators"]:
        lines.append(f"{g['generator']:<16} {g['n']:>6} {g['share']:>8.1%} {g['rejection_rate']:>9.1%}")
    lines.append("")
    if not v["score_bins"]:
        lines.append("scores: no candidate_scores rows for the chosen candidates (run the vlm_score stage)")
    else:
        lines.append(f"scores ({v['scorer']}, {v['n_scored']} chosen candidates scored): rejection by total")
        for b in v["score_bins"]:
            rr = "-" if b["rejection_rate"] is None else f"{b['rejection_rate']:.1%}"
            lines.append(f"  total {b['score']:>3}: n {b['n']:>5}  rejected {rr:>6}")

        def f(x: float | None) -> str:
            return "-" if x is None else f"{x:.3f}"

        lines.append(f"  Spearman rho {f(v['spearman_rho'])}  AUC {f(v['auc'])}  point-biserial r "
                     f"{f(v['point_biserial_r'])}")
        lines.append("  per-criterion AUC: " + ", ".join(f"{c['criterion']} {f(c['auc'])}" for c in v["criterion_auc"]))
        cov = v.get("top2_coverage")
        lines.append(f"  scorer top-2 coverage of human choices: {'-' if cov is None else f'{cov:.1%}'} "
                     f"({v.get('n_top2_tasks', 0)} tasks)")
    lines.append("")
    lines.append("batch pass rates")
    for p in v["batch_pass_rates"]:
        lines.append(f"  {p['kind']:<10} {p['split']:<16} {p['passed']:>4} / {p['reviewed']:<4} "
                     f"{p['pass_rate']:.1%}")
    return lines


def write_validation_html(v: dict[str, Any], path: Path | str) -> Path:
    """A standalone HTML report of :func:`validation_stats`."""
    from datagen.stats import _table_html

    parts = ["<h1>Pipeline validation against human judgement</h1>",
             f"<p>{html.escape(format_validation(v)[0])}</p>",
             _table_html(v["generators"], "Per generator: share of accepted selections, human rejection rate"),
             _table_html(v["score_bins"], f"Score total vs rejection ({v['scorer'] or 'no scorer'})")]
    if v["score_bins"]:
        summary = [{"figure": k, "value": v.get(k)} for k in ("spearman_rho", "auc", "point_biserial_r",
                                                              "top2_coverage")]
        parts += [_table_html(summary, "Agreement of the scorer with the annotators"),
                  _table_html(v["criterion_auc"], "Per-criterion AUC")]
    parts.append(_table_html(v["batch_pass_rates"], "Batch pass rates per split"))
    style = "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}td,th{border:1px solid #ccc;" \
            "padding:3px 8px;text-align:right}"
    p = Path(path)
    p.write_text("<!doctype html><html><head><meta charset='utf-8'><title>pipeline validation</title>"
                 f"<style>{style}</style></head><body>{''.join(parts)}</body></html>")
    return p
