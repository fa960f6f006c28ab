"""End to end on the session's synthetic workspaces: eval CLI, rerun skipping, export, eval predictions,
stats, the training Dataset over a real export."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas.omni3d import omni3d_is_ignore
from tests.conftest import SCENES

REPO = Path(__file__).resolve().parents[1]


def _row(ev, generator, step="rotated"):
    return next(r for r in ev["by_generator"] if r["generator"] == generator and r["step"] == step)


def test_eval_candidates_cli_json(workspaces):
    p = subprocess.run([sys.executable, "-m", "datagen.cli", "eval", "candidates", "-w", str(workspaces["masks"].root),
                        "--json"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert set(d) >= {"by_generator", "best_of", "by_category"}
    keys = {"generator", "step", "n", "median_iou", "mean_iou", "acc25", "acc50", "center_err_rel", "size_err",
            "yaw_err_deg"}
    assert all(keys <= set(r) for r in d["by_generator"])


def test_rerun_skips_everything(workspaces):
    from datagen.engine.planner import pipeline_order
    from datagen.engine.runner import run_stages

    ws = workspaces["masks"]
    rep = run_stages(ws, pipeline_order(ws.config()), workers=1)
    assert all(s.shards_run == 0 for s in rep.stages)


def test_export_loads_under_omni3d_rules(workspaces, tmp_path):
    from datagen.export.omni3d import export_split

    ws = workspaces["masks"]
    rep = export_split(ws, "all", tmp_path / "exp")
    data = json.loads((tmp_path / "exp" / "all.json").read_text())
    assert set(data) == {"info", "images", "categories", "annotations"}
    assert len(data["images"]) == rep.images == SCENES and rep.depth_maps == SCENES
    heights = {im["id"]: im["height"] for im in data["images"]}
    for im in data["images"]:
        assert {"id", "dataset_id", "file_path", "width", "height", "K", "src_90_rotate", "src_flagged"} <= set(im)
        assert np.asarray(im["K"]).shape == (3, 3) and isinstance(im["id"], int)
        d = np.load(tmp_path / "exp" / "depth" / "all" / f"{im['dataset_id']}_{im['id']}.npz")["depth"]
        assert d.shape == (im["height"], im["width"]) and np.nanmax(d) > 100  # millimetres
    fields = {"id", "image_id", "category_id", "category_name", "valid3D", "bbox2D_tight", "bbox2D_proj",
              "bbox2D_trunc", "bbox3D_cam", "center_cam", "dimensions", "R_cam", "behind_camera", "visibility",
              "truncation", "segmentation_pts", "lidar_pts", "depth_error", "ignore3D", "ignore_reasons",
              "human_quality", "source_model", "selection_method", "score_total", "datagen_id"}
    status = {r["annotation_id"]: r for r in ws.query("SELECT * FROM annotation_status").to_pylist()}
    n_valid = 0
    for a in data["annotations"]:
        assert fields <= set(a), fields - set(a)
        assert isinstance(a["valid3D"], bool) and a["ignore3D"] in (0, 1)
        assert np.asarray(a["bbox3D_cam"]).shape == (8, 3) and len(a["bbox2D_tight"]) == 4
        assert a["lidar_pts"] != 0 and a["segmentation_pts"] != 0  # unknown is -1, never 0
        if a["valid3D"]:
            n_valid += 1
            assert not omni3d_is_ignore(a, heights[a["image_id"]]), a
            assert status[a["datagen_id"]]["ignore3D"] == 0
            assert a["source_model"] in ("ransac_pca", "prior_fit", "mesh_complete")
        else:
            assert a["ignore3D"] == 1 and a["ignore_reasons"], a
    assert n_valid > 0 and rep.valid == n_valid


def test_eval_predictions_on_the_demo_candidates(workspaces, tmp_path):
    """Candidates exported as predictions, scored against the GT boxes the synth wrote."""
    from datagen.evaluation import evaluate
    from datagen.export.omni3d import export_split

    ws = workspaces["masks"]
    export_split(ws, "all", tmp_path, fmt="predictions")
    preds = json.loads((tmp_path / "all_predictions.json").read_text())
    export_split(ws, "all", tmp_path)
    gt = json.loads((tmp_path / "all.json").read_text())
    # ground truth: the synth's own boxes, in the export's id space
    by_datagen = {r["annotation_id"]: r["gt_box3d"] for r in ws.query("SELECT annotation_id, gt_box3d FROM objects")
                  .to_pylist()}
    for a in gt["annotations"]:
        g = by_datagen.get(a["datagen_id"])
        a.update({"center_cam": g["center_cam"], "dimensions": g["dimensions"], "R_cam": g["R_cam"],
                  "valid3D": True, "ignore3D": 0, "behind_camera": False, "lidar_pts": -1,
                  "segmentation_pts": -1, "depth_error": -1})
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    result = evaluate(gt, preds)
    assert 0 < result["AP3D"] <= 100 and result["AP_dist"] is not None and result["ODS"] is not None
    cmd = [sys.executable, "-m", "datagen.cli", "eval", "predictions", str(tmp_path / "all_predictions.json"),
           "--gt", str(tmp_path / "gt.json"), "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["AP3D"] == pytest.approx(result["AP3D"]) and {"AP_dist", "ODS", "mATE"} <= set(out)


def test_export_parquet_has_the_same_content(workspaces, tmp_path):
    import pyarrow.parquet as pq

    from datagen.export.omni3d import export_split

    ws = workspaces["masks"]
    export_split(ws, "all", tmp_path / "j", depth=False)
    rep = export_split(ws, "all", tmp_path / "p", fmt="parquet", depth=False)
    js = json.loads((tmp_path / "j" / "all.json").read_text())
    anns = pq.read_table(tmp_path / "p" / "all" / "annotations.parquet").to_pylist()
    assert len(anns) == len(js["annotations"]) == rep.annotations
    by_id = {a["id"]: a for a in js["annotations"]}
    for a in anns:
        j = by_id[a["id"]]
        assert a["valid3D"] == j["valid3D"] and a["datagen_id"] == j["datagen_id"]
        np.testing.assert_allclose(a["center_cam"], j["center_cam"])
    assert pq.read_table(tmp_path / "p" / "all" / "images.parquet").num_rows == len(js["images"])


def test_split_export_keeps_val_test_out_of_train(workspaces, tmp_path):
    from datagen.export.omni3d import export_split

    ws = workspaces["masks"]
    ids = {}
    for split in ("val", "test", "train_synthetic", "train_human"):
        export_split(ws, split, tmp_path, depth=False)
        ids[split] = {im["datagen_id"] for im in json.loads((tmp_path / f"{split}.json").read_text())["images"]}
    assert ids["val"] and ids["test"] and ids["train_synthetic"] and not ids["train_human"]
    assert not (ids["val"] & ids["test"]) and not ((ids["val"] | ids["test"]) & ids["train_synthetic"])
    assert len(set().union(*ids.values())) == SCENES


def test_stats_table_and_html(workspaces, tmp_path):
    from datagen.stats import compute_stats, write_html

    st = compute_stats(workspaces["masks"])
    total = next(r for r in st["dataset"] if r["split"] is None)
    assert total["images"] == SCENES and total["annotations"] > 0 and total["valid_3d"] <= total["annotations"]
    assert {r["split"] for r in st["dataset"] if r["split"]} >= {"val", "test", "train_synthetic"}
    assert sum(h["boxes"] for h in st["depth_histogram"]) == total["valid_3d"]
    gens = {g["generator"]: g for g in st["generators"]}
    assert gens["ransac_pca"]["selected"] > 0 and gens["tight_pca_baseline"]["selected"] == 0
    assert sum(g["selected_share"] or 0 for g in gens.values()) == pytest.approx(1.0)
    assert {f["filter"] for f in st["filters"]} >= {"edge_contact", "projection_ratio", "size_absolute"}
    write_html(st, tmp_path / "r.html")
    html = (tmp_path / "r.html").read_text()
    assert "<table>" in html and html.count("data:image/png;base64") == 3


def test_training_dataset_reads_a_real_export(workspaces, tmp_path):
    from datagen.export.omni3d import export_split
    from training.dataset import Omni3DExportDataset

    export_split(workspaces["masks"], "all", tmp_path)
    ds = Omni3DExportDataset(tmp_path, "all", mode="image")
    assert len(ds) == SCENES
    item = ds[0]
    assert item["depth"] is not None and float(item["depth"].max()) > 0.5  # metres
    assert item["boxes2d"].shape[0] == item["ignore"].shape[0] > 0
    prompts = Omni3DExportDataset(tmp_path, "all", mode="prompt")
    assert len(prompts) >= len(ds)
