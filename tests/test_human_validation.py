"""`stats --validation`'s score figures on a hand-made workspace: six accepted human selections whose
chosen candidates have known scorer totals (bins, AUC by hand, Spearman / point-biserial against scipy,
per-criterion AUC, top-2 coverage), and the HTML report."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
from scipy.stats import pearsonr, spearmanr

from datagen.human import append_rows
from datagen.human.validation import auc, validation_stats, write_validation_html
from datagen.store import Workspace

T0 = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
# (chosen total, rejected, other shown totals)
CASES = [(11, 0, [9, 3]), (10, 0, [10, 11]), (9, 0, [2]), (7, 0, [8, 9]), (8, 1, [1]), (5, 1, [6, 7])]


def _scores(cid: str, ann: str, total: int) -> dict:
    # criteria summing to total: category first, then 2 per criterion
    parts, left = [], total
    for hi in (1, 2, 2, 2, 2, 2):
        v = min(hi, left)
        parts.append(v)
        left -= v
    return {"annotation_id": ann, "candidate_id": cid, "scorer": "geometric", "model": "m",
            "category": parts[0], "scale": parts[1], "translation": parts[2], "shape": parts[3],
            "rotation": parts[4], "tilt": parts[5], "total": total}


@pytest.fixture(scope="module")
def vws(tmp_path_factory):
    ws = Workspace.init(tmp_path_factory.mktemp("val") / "ws")
    tasks, sels, scores = [], [], []
    for i, (tot, rej, others) in enumerate(CASES):
        ann = f"synth:{i}"
        ids = [f"{ann}|g{k}" for k in range(1 + len(others))]
        cands = [{"letter": "ABC"[k], "candidate_id": c, "generator": "gen_a" if i % 2 else "gen_b",
                  "crop_png": "x.png", "view_pngs": ["a", "b", "c"]} for k, c in enumerate(ids)]
        tasks.append({"task_id": f"t{i:016d}", "batch_id": "b1", "position": i, "role": "regular", "split": "val",
                      "image_id": "im", "annotation_id": ann, "category_id": "chair", "box_xyxy": [0, 0, 1, 1],
                      "candidates": cands, "overlay_png": "o.png", "seed": 0, "created_at": T0})
        sels.append({"annotation_id": ann, "candidate_id": ids[0], "method": "human",
                     "quality": "unacceptable_3d" if rej else "good_fit", "annotator_id": "x", "batch_id": "b1",
                     "task_id": f"t{i:016d}", "judgement_id": f"j{i}"})
        scores += [_scores(c, ann, t) for c, t in zip(ids, [tot, *others], strict=True)]
    append_rows(ws, "tasks", tasks, writer="build")
    append_rows(ws, "selections_human", sels, writer="tasks_ingest")
    append_rows(ws, "candidate_scores", scores, writer="vlm_score")
    return ws


def test_score_figures(vws, tmp_path):
    v = validation_stats(vws)
    assert v["scorer"] == "geometric" and v["n_scored"] == 6
    bins = {b["score"]: b for b in v["score_bins"]}
    assert {k: b["n"] for k, b in bins.items()} == {"<7": 1, "7": 1, "8": 1, "9": 1, "10": 1, "11": 1}
    assert bins["<7"]["rejection_rate"] == 1.0 and bins["11"]["rejection_rate"] == 0.0
    # accepted totals 11, 10, 9, 7 against rejected 8, 5: 7 of 8 pairs ordered
    assert v["auc"] == pytest.approx(7 / 8)
    tot = np.array([c[0] for c in CASES], float)
    acc = 1 - np.array([c[1] for c in CASES])
    assert v["spearman_rho"] == pytest.approx(spearmanr(tot, acc).statistic)
    assert v["point_biserial_r"] == pytest.approx(pearsonr(tot, acc).statistic)
    assert {c["criterion"] for c in v["criterion_auc"]} == {"category", "scale", "translation", "shape", "rotation",
                                                            "tilt"}
    # top 2 of each task's shown totals: 11 yes, 10 (10, 11) yes, 9 yes, 7 (8, 9) no, 8 yes, 5 (6, 7) no
    assert v["top2_coverage"] == pytest.approx(4 / 6)
    g = {r["generator"]: r for r in v["generators"]}
    assert g["gen_a"]["rejection_rate"] == pytest.approx(1 / 3) and g["gen_b"]["rejection_rate"] == pytest.approx(1 / 3)
    p = write_validation_html(v, tmp_path / "v.html")
    assert "Per-criterion AUC" in p.read_text()


def test_auc_edge_cases():
    assert auc(np.array([1.0, 2.0]), np.array([True, True])) is None
    assert auc(np.array([1.0, 1.0]), np.array([True, False])) == 0.5
