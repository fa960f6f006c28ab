"""Candidate quality on the session's synthetic scenes with known boxes (the issue's bars).

Issue 3's bars: refined ransac_pca (after translate + rotate) reaches median 3D IoU >= 0.5 with masks
and box-only, and box-only its share of IoU >= 0.5 is at least 15 points above tight_pca_baseline's;
sparse depth is reported too. Measured on `--preset eval` scenes (seeds 7 / 11 / 5; seed 7 is this
session's set), box-only: 0.523 / 0.507 / 0.531 (masks 0.66 / 0.60 / 0.65), so the box-only bar
holds with little margin on seed 11; the regression floors below are what CI holds the code to
beside the bars.

Issue 10's LiDAR bar (A.1), on `synth --preset lidar` box-only: every object whose GT box holds
>= 30 returns gets candidates, and the refined best of candidates has IoU >= 0.25 on >= 60 % of
them. Measured with 16 scenes per seed (7 / 11 / 5): 56 / 73 / 71 such objects, all with
candidates, 98 / 97 / 96 % at IoU >= 0.25, median 0.69 / 0.72 / 0.75; this module's 5 scenes of
seed 7: 18 objects, all with candidates, 100 %, median 0.73.
"""

from __future__ import annotations

import pytest

from datagen.evaluation.candidates import evaluate_candidates


def _row(ev, generator, step="rotated"):
    return next(r for r in ev["by_generator"] if r["generator"] == generator and r["step"] == step)


@pytest.fixture(scope="module")
def evals(workspaces):
    return {name: evaluate_candidates(ws) for name, ws in workspaces.items()}


def test_issue_bar_median_with_masks(evals):
    assert _row(evals["masks"], "ransac_pca")["median_iou"] >= 0.5


def test_issue_bar_median_box_only(evals):
    assert _row(evals["box_only"], "ransac_pca")["median_iou"] >= 0.5


def test_box_only_share_of_iou50_beats_the_baseline_by_15_points(workspaces, evals):
    ws = workspaces["box_only"]
    assert ws.query("SELECT count(*) AS n FROM objects WHERE mask_rle IS NOT NULL").to_pylist()[0]["n"] == 0
    refined, base = _row(evals["box_only"], "ransac_pca"), _row(evals["box_only"], "tight_pca_baseline")
    assert refined["acc50"] - base["acc50"] >= 0.15, (refined, base)


def test_regression_floors(evals):
    """Below the issue's bars, above what the code reaches today minus noise: catches regressions."""
    masks, box, sparse = (_row(evals[k], "ransac_pca") for k in ("masks", "box_only", "sparse"))
    assert masks["n"] >= 60 and masks["median_iou"] >= 0.55 and masks["acc25"] >= 0.8, masks
    assert box["acc25"] >= 0.65, box
    assert sparse["n"] > 0 and sparse["median_iou"] >= 0.48, sparse
    for ev in evals.values():
        assert _row(ev, "ransac_pca")["acc50"] > _row(ev, "tight_pca_baseline")["acc50"]
        assert set(ev["best_of"]) == {"raw", "translated", "rotated"}


def test_prior_fit_candidates_are_reported(evals):
    pf = _row(evals["masks"], "prior_fit")
    assert pf["n"] > 0 and pf["acc25"] >= 0.75, pf


# ----------------------------------------------------------------------------- sparse LiDAR depth


LIDAR_SCENES, LIDAR_SEED = 5, 7


@pytest.fixture(scope="module")
def lidar_eval(tmp_path_factory):
    """`synth --preset lidar` (KITTI-like street, spinning 64-beam LiDAR projected into the image),
    ingested as Omni3D with --depth and --no-masks, candidates refined through rotate."""
    from datagen.demo import DEMO_OVERRIDES
    from datagen.engine.planner import pipeline_order
    from datagen.engine.runner import run_stages
    from datagen.ingest import ingest_omni3d
    from datagen.store import Workspace
    from datagen.synth import generate_scenes

    root = tmp_path_factory.mktemp("lidar")
    generate_scenes(root / "scenes", LIDAR_SCENES, LIDAR_SEED, preset="lidar")
    ws = Workspace.init(root / "ws", DEMO_OVERRIDES)
    ingest_omni3d(ws, root / "scenes" / "omni3d.json", root / "scenes", depth_dir=root / "scenes" / "depth",
                  no_masks=True)
    order = pipeline_order(ws.config())
    report = run_stages(ws, order[: order.index("rotate") + 1], workers=2)
    assert report.ok, [f for s in report.stages for f in s.failures]
    return ws, evaluate_candidates(ws, min_returns=30)


def test_issue_bar_lidar_every_object_with_30_returns_gets_candidates(lidar_eval):
    ws, ev = lidar_eval
    r = ev["returns"]
    assert r["n_objects"] >= 15, r
    assert r["with_candidates"] == r["n_objects"], r["without_candidates"]
    src = ws.query("SELECT DISTINCT points_source FROM object_points").to_pylist()
    assert [x["points_source"] for x in src] == ["box_sparse"]


def test_issue_bar_lidar_refined_best_of_share_iou25(lidar_eval):
    _, ev = lidar_eval
    best = ev["returns"]["best_of"]["rotated"]
    assert best["acc25"] >= 0.6, best
    # Regression floors, below what the code reaches on these scenes (see the module docstring).
    assert best["acc25"] >= 0.85 and best["median_iou"] >= 0.55, best


def test_eval_candidates_cli_reports_objects_with_returns(lidar_eval):
    import json
    import subprocess
    import sys

    ws, ev = lidar_eval
    p = subprocess.run([sys.executable, "-m", "datagen.cli", "eval", "candidates", "-w", str(ws.root),
                        "--min-returns", "30", "--json"], capture_output=True, text=True, check=True)
    r = json.loads(p.stdout)["returns"]
    assert r["n_objects"] == ev["returns"]["n_objects"] and r["min_returns"] == 30
    assert r["best_of"]["rotated"]["acc25"] == pytest.approx(ev["returns"]["best_of"]["rotated"]["acc25"])
def test_mesh_complete_on_partly_visible_objects(workspaces):
    """Issue 15's bar (measured on three 30-scene sets, README): on objects with visibility < 0.6 the
    share of refined mesh_complete boxes with IoU >= 0.25 beats ransac_pca's by >= 5 points. The test
    session's set holds only ~10 such objects, so here it must not fall below ransac_pca's."""
    ev = evaluate_candidates(workspaces["masks"], max_visibility=0.6)
    mc, rp = _row(ev, "mesh_complete"), _row(ev, "ransac_pca")
    assert mc["n"] >= 8 and mc["n"] == rp["n"], (mc, rp)
    assert mc["acc25"] >= rp["acc25"], (mc, rp)


def test_best_of_the_cpu_generators_beats_each_of_them(evals):
    for ev in (evals["masks"], evals["box_only"]):
        best = ev["best_of"]["rotated"]
        for g in ("ransac_pca", "prior_fit", "mesh_complete"):
            single = _row(ev, g)
            assert best["median_iou"] > single["median_iou"] and best["acc25"] >= single["acc25"], (g, best, single)
        assert ev["best_of_five"]["rotated"] == best  # three real generators: the cap keeps them all


def test_box_only_best_of_not_below_issue_21s_start(evals):
    """Issue 21: the existing eval sets may not get worse. On this session's box-only set the
    refined best-of median was 0.628 before issue 21's lifting changes; with the band median on by
    default (candidates.points.thin_min_support=5) it fell to 0.620 (lamps and the median object
    lost), with it off (the default now) it is 0.633."""
    best = evals["box_only"]["best_of"]["rotated"]
    assert best["median_iou"] >= 0.625 and best["acc25"] >= 0.85, best
