"""Candidates computed elsewhere: `datagen candidates import` on a small synthetic workspace.

Files are written by the library's own writer from perturbed ground truth. Checked: every bad-row
case becomes an error row naming the file and line while the good rows are kept; the same file
imported twice adds nothing; a box given with another K lands where it looked; an import marks
translate and everything after it stale and the next run refines the imported rows; with three
CPU generators and imports the cap leaves at most five candidates per annotation, and eval reports
every generator.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datagen.demo import DEMO_OVERRIDES, build_workspace
from datagen.engine.planner import pipeline_order, plan
from datagen.engine.runner import run_stages
from datagen.evaluation.candidates import evaluate_candidates
from datagen.geometry.boxes import box_corners, matrix_to_quat, rot_y
from datagen.geometry.camera import project_points, rebase_boxes_intrinsics, scale_intrinsics
from datagen.lifting.imports import CandidateImportError, import_candidates, write_candidates
from datagen.synth import generate_scenes

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("imports")
    generate_scenes(root / "scenes", 3, 21, preset="eval")
    ws, report = build_workspace(root / "ws", root / "scenes", overrides=DEMO_OVERRIDES, workers=1)
    assert report.ok
    return ws


def _objects(ws) -> list[dict]:
    return ws.query("SELECT o.annotation_id, o.image_id, o.shard, o.source_annotation_id, o.bbox_xyxy, o.gt_box3d, "
                    "g.K_px, g.working_width, g.working_height, i.width, i.height FROM objects o "
                    "JOIN geometry g USING (image_id) JOIN images i USING (image_id) "
                    "WHERE o.annotation_id IN (SELECT annotation_id FROM object_points) "
                    "ORDER BY o.annotation_id").to_pylist()


def _perturbed(o: dict, rng: np.random.Generator, cm: float, rel: float, deg: float) -> dict:
    """A row near GT: centre within cm, size within rel, yaw within deg (Omni3D fields)."""
    gt = o["gt_box3d"]
    c = np.asarray(gt["center_cam"]) + rng.uniform(-cm, cm, 3) / 100.0
    d = np.asarray(gt["dimensions"]) * (1.0 + rng.uniform(-rel, rel, 3))
    R = np.asarray(gt["R_cam"]) @ rot_y(np.deg2rad(rng.uniform(-deg, deg)))
    return {"annotation_id": o["annotation_id"], "center_cam": c, "dimensions": d, "R_cam": R, "score": 0.9}


def _count(ws, sql: str) -> int:
    return int(ws.query(sql).to_pylist()[0]["n"])


def test_bad_rows_become_error_rows_and_good_rows_are_kept(ws, tmp_path):
    objs = _objects(ws)
    rng = np.random.default_rng(0)
    gt = objs[0]["gt_box3d"]
    c, d, R = (np.asarray(gt[k]) for k in ("center_cam", "dimensions", "R_cam"))
    good = [
        _perturbed(objs[0], rng, 4, 0.04, 4),
        {"source_annotation_id": objs[1]["source_annotation_id"], "box10": np.r_[c, d, matrix_to_quat(R)]},
        {"image_id": objs[2]["image_id"], "bbox2D": objs[2]["bbox_xyxy"],
         "bbox3D_cam": box_corners(*(np.asarray(objs[2]["gt_box3d"][k]) for k in ("center_cam", "dimensions",
                                                                                   "R_cam")))},
    ]
    bad = [
        {"annotation_id": "synth:999999", "center_cam": c, "dimensions": d, "R_cam": R},  # unknown object
        {"annotation_id": objs[3]["annotation_id"], "center_cam": c, "dimensions": [0.5, 0.0, 1.0], "R_cam": R},
        {"annotation_id": objs[4]["annotation_id"], "center_cam": c, "dimensions": d, "R_cam": 1.5 * R},
        {"annotation_id": objs[0]["annotation_id"], "center_cam": c, "dimensions": d, "R_cam": R},  # duplicate
        {"image_id": objs[2]["image_id"], "bbox2D": [0.0, 0.0, 3.0, 3.0], "center_cam": c, "dimensions": d,
         "R_cam": R},  # matches no object
    ]
    path = write_candidates(good + bad, tmp_path / "boxes.jsonl")
    with open(path, "a") as f:
        f.write(json.dumps({"annotation_id": objs[5]["annotation_id"], "center_cam": [float("nan"), 0.0, 3.0],
                            "dimensions": d.tolist(), "R_cam": R.tolist()}) + "\n")  # NaN (json writes NaN)
        f.write("{not json\n")
    rep = import_candidates(ws, "model_a", [path], source="synth")
    assert rep.imported == 3 and rep.errors == 7, rep
    assert rep.error_kinds == {"unknown_object": 1, "degenerate_box": 1, "bad_rotation": 1, "duplicate": 1,
                               "unmatched": 1, "nan": 1, "bad_json": 1}
    errs = {r["key"]: r for r in ws.query("SELECT * FROM errors WHERE stage = 'import'").to_pylist()}
    assert {k.split(":")[-1] for k in errs} == {"4", "5", "6", "7", "8", "9", "10"}
    assert all(r["file"] == str(path) and str(path) in r["message"] for r in errs.values())
    rows = ws.query("SELECT * FROM candidates_raw WHERE generator = 'model_a' ORDER BY annotation_id").to_pylist()
    assert {r["annotation_id"] for r in rows} == {o["annotation_id"] for o in objs[:3]}
    assert all(r["method"] == "import" and r["n_points"] > 0 for r in rows)

    # The same file again adds nothing: no rows, no errors.
    n_rows = _count(ws, "SELECT count(*) AS n FROM candidates_raw")
    n_err = _count(ws, "SELECT count(*) AS n FROM errors")
    again = import_candidates(ws, "model_a", [path], source="synth")
    assert again.already_imported == [str(path)] and again.imported == 0
    assert _count(ws, "SELECT count(*) AS n FROM candidates_raw") == n_rows
    assert _count(ws, "SELECT count(*) AS n FROM errors") == n_err

    # A later file for a pair already imported: an error, unless --replace.
    later = write_candidates([_perturbed(objs[0], rng, 1, 0.01, 1)], tmp_path / "later.jsonl")
    rep2 = import_candidates(ws, "model_a", [later])
    assert rep2.imported == 0 and rep2.error_kinds == {"exists": 1}
    later2 = write_candidates([_perturbed(objs[0], np.random.default_rng(5), 1, 0.01, 1)], tmp_path / "l2.parquet")
    rep3 = import_candidates(ws, "model_a", [later2], replace=True)
    assert rep3.imported == 1 and rep3.replaced == 1
    ids = ws.query("SELECT candidate_id FROM candidates_raw WHERE generator = 'model_a'")["candidate_id"].to_pylist()
    assert len(ids) == len(set(ids)) == 3


def test_refused_imports(ws, tmp_path):
    path = write_candidates([{"annotation_id": "x", "box10": [0, 0, 3, 1, 1, 1, 1, 0, 0, 0]}], tmp_path / "a.jsonl")
    with pytest.raises(CandidateImportError, match="computed by the candidates stage"):
        import_candidates(ws, "ransac_pca", [path], computed=["ransac_pca", "prior_fit"])
    with pytest.raises(CandidateImportError, match="no such file"):
        import_candidates(ws, "m", [tmp_path / "missing.jsonl"])
    with pytest.raises(ValueError, match="row 0: no box"):
        write_candidates([{"annotation_id": "x"}], tmp_path / "b.jsonl")


def test_boxes_given_in_another_camera_land_in_the_same_place(ws, tmp_path):
    o = _objects(ws)[6]
    gt = o["gt_box3d"]
    c, d, R = (np.asarray(gt[k]) for k in ("center_cam", "dimensions", "R_cam"))
    K_ws = scale_intrinsics(np.asarray(o["K_px"]), o["width"] / o["working_width"], o["height"] / o["working_height"])
    # The same camera at another resolution's pixels would be a plain rescale; here a model assumed another
    # camera: 20% longer focal, shifted principal point. Its box looks like GT's in the image under that camera.
    K_src = K_ws.copy()
    K_src[0, 0] *= 1.2
    K_src[1, 1] *= 1.2
    K_src[:2, 2] += (6.0, -4.0)
    uv_gt = project_points(box_corners(c, d, R), K_ws)
    c_src, _, R_src = rebase_boxes_intrinsics(c, d, R, K_ws, K_src)  # what that model would have written
    uv_src = project_points(box_corners(c_src, d, R_src), K_src)
    # It looks like GT in the image under its own camera: the centre's pixel exactly, the corners within 5%
    # of the box's size (a rigid box's perspective cannot match under another focal length exactly).
    size = float(np.max(uv_gt.max(0) - uv_gt.min(0)))
    assert np.abs(uv_src - uv_gt).max() < 0.05 * size
    assert np.allclose(project_points(c_src, K_src), project_points(c, K_ws), atol=1e-6)
    rows = [{"annotation_id": o["annotation_id"], "center_cam": c_src, "dimensions": d, "R_cam": R_src, "K": K_src},
            {"annotation_id": _objects(ws)[7]["annotation_id"], **{k: np.asarray(_objects(ws)[7]["gt_box3d"][k])
                                                                   for k in ("center_cam", "dimensions", "R_cam")},
             "K": K_ws}]  # the workspace's own K: nothing to convert
    rep = import_candidates(ws, "model_k", [write_candidates(rows, tmp_path / "k.jsonl")])
    assert rep.imported == 2, rep
    got = {r["annotation_id"]: r for r in ws.query(
        "SELECT * FROM candidates_raw WHERE generator = 'model_k'").to_pylist()}
    g = got[o["annotation_id"]]
    uv = project_points(box_corners(np.asarray(g["center_cam"]), np.asarray(g["dimensions"]), np.asarray(g["R_cam"])),
                        K_ws)
    # Back where GT is (corner order may differ after canonicalisation: compare the projected outline).
    assert np.allclose(uv.min(0), uv_gt.min(0), atol=0.01) and np.allclose(uv.max(0), uv_gt.max(0), atol=0.01)
    assert np.allclose(g["center_cam"], c, atol=1e-6) and not np.allclose(c_src, c, atol=0.1)
    same = got[_objects(ws)[7]["annotation_id"]]
    assert np.allclose(same["center_cam"], _objects(ws)[7]["gt_box3d"]["center_cam"], atol=1e-6)


def test_import_marks_translate_and_downstream_stale_and_run_refines(ws, tmp_path):
    cfg = ws.config()
    stages = pipeline_order(cfg)
    assert run_stages(ws, stages, workers=1).ok  # the earlier tests' imports are refined first
    assert all(p.shards_to_run == 0 for p in plan(ws, stages, cfg))
    objs = _objects(ws)
    rng = np.random.default_rng(1)
    near = [_perturbed(o, rng, 4, 0.04, 4) for o in objs]
    far = [_perturbed(o, rng, 25, 0.3, 25) for o in objs]
    mid = [_perturbed(o, rng, 10, 0.1, 10) for o in objs]
    for name, rows in (("gt_near", near), ("gt_far", far), ("gt_mid", mid)):
        assert import_candidates(ws, name, [write_candidates(rows, tmp_path / f"{name}.parquet")]).imported == len(rows)
    p = {x.stage: x for x in plan(ws, stages, cfg)}
    assert p["candidates"].shards_to_run == 0 and p["geometry"].shards_to_run == 0
    assert p["translate"].reasons.get("stale", 0) >= 1 and p["rotate"].reasons.get("stale", 0) >= 1
    assert all(p[s].shards_to_run == 1 for s in ("rules", "sizes", "cap", "select"))
    rep = run_stages(ws, stages, workers=1)
    assert rep.ok
    assert all(x.shards_to_run == 0 for x in plan(ws, stages, cfg))

    # Refinement keeps good imported boxes good.
    ev = evaluate_candidates(ws)
    near_rot = next(r for r in ev["by_generator"] if r["generator"] == "gt_near" and r["step"] == "rotated")
    assert near_rot["n"] == len(objs) and near_rot["median_iou"] >= 0.6, near_rot
    gens = {r["generator"] for r in ev["by_generator"]}
    assert {"ransac_pca", "prior_fit", "mesh_complete", "gt_near", "gt_far", "gt_mid", "model_a"} <= gens
    assert set(ev["best_of_five"]) == {"raw", "translated", "rotated"}

    # At most five surviving candidates per annotation after the filters and the cap; the cap's rows say why.
    worst = _count(ws, """SELECT max(n) AS n FROM (SELECT annotation_id, count(*) AS n FROM final_candidates c
        WHERE generator <> 'tight_pca_baseline' AND candidate_id NOT IN
          (SELECT candidate_id FROM filter_results WHERE NOT passed AND candidate_id IS NOT NULL)
        GROUP BY annotation_id)""")
    assert worst <= 5
    capped = ws.query("SELECT * FROM filter_results WHERE filter = 'candidate_cap'").to_pylist()
    assert capped and all(not r["passed"] and r["value"] > 5 and r["stage"] == "cap" for r in capped)
    # Ranked by select.generator_priority: an unlisted, imported name ranks after every listed one.
    listed = set(cfg["select"].generator_priority)
    assert all(r["candidate_id"].split("|")[1] not in listed for r in capped)
    st = ws.query("SELECT max(n_surviving) AS n FROM annotation_status").to_pylist()[0]["n"]
    assert st <= 5

    # A rerun of the candidates stage rewrites its own parts only: the imported rows stay.
    before = _count(ws, "SELECT count(*) AS n FROM candidates_raw WHERE method = 'import'")
    assert run_stages(ws, ["candidates"], force=["candidates"], workers=1).ok
    assert _count(ws, "SELECT count(*) AS n FROM candidates_raw WHERE method = 'import'") == before > 0


def test_cli_import_and_eval(ws, tmp_path):
    o = _objects(ws)[0]
    path = write_candidates([_perturbed(o, np.random.default_rng(2), 4, 0.04, 4)], tmp_path / "cli.jsonl")
    cmd = [sys.executable, "-m", "datagen.cli", "candidates", "import", "-w", str(ws.root), str(path)]
    p = subprocess.run(cmd + ["--generator", "cli_gen", "--json"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["imported"] == 1
    p = subprocess.run(cmd + ["--generator", "ransac_pca"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 2 and "computed by the candidates stage" in p.stderr
    p = subprocess.run([sys.executable, "-m", "datagen.cli", "eval", "candidates", "-w", str(ws.root),
                        "--max-visibility", "0.9", "--json"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert "best_of_five" in json.loads(p.stdout)
