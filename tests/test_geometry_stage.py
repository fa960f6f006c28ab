"""Geometry stage: depth artifact, working resolution, K and gravity with their sources and fallbacks."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from datagen.engine.runner import run_stages
from datagen.geometry.camera import scale_intrinsics
from datagen.ingest import ingest_coco, ingest_omni3d
from datagen.store import Workspace
from datagen.synth import generate_scenes


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("geo")
    generate_scenes(root, 3, 5, width=320, height=240)
    return root


def _ws(tmp_path, scenes, sets=()):
    ws = Workspace.init(tmp_path / "ws", list(sets))
    ingest_omni3d(ws, scenes / "omni3d.json", scenes, depth_dir=scenes / "depth")
    rep = run_stages(ws, ["geometry"], workers=1)
    assert rep.ok
    rows = {r["image_id"]: r for r in ws.read("geometry").to_pylist()}
    gt = {f"omni3d:{im['id']}": im for im in json.loads((scenes / "omni3d.json").read_text())["images"]}
    return ws, rows, gt


def test_dataset_K_gravity_and_depth_artifact(tmp_path, scenes):
    ws, rows, gt = _ws(tmp_path, scenes)
    assert len(rows) == 3
    for image_id, r in rows.items():
        assert (r["K_source"], r["gravity_source"]) == ("dataset", "dataset")
        np.testing.assert_allclose(r["K_px"], gt[image_id]["K"])  # depth at the image's resolution: scale 1
        assert r["working_scale"] == 1.0 and (r["working_width"], r["working_height"]) == (320, 240)
        depth = np.load(ws.abspath(r["depth_artifact"]))
        assert depth.dtype == np.float32 and depth.shape == (240, 320)
        png = np.asarray(Image.open(scenes / "depth" / f"{int(image_id.split(':')[1]):06d}.png"), dtype=np.float64)
        np.testing.assert_allclose(depth, png / 1000.0, atol=1e-6)  # metres, 0 = no measurement
        assert 0.5 < r["valid_depth_share"] <= 1.0
        assert r["floor_normal"] is not None and r["floor_offset_m"] > 0.5  # the camera stands above the floor


def test_estimated_gravity_matches_the_dataset(tmp_path, scenes):
    _, rows, gt = _ws(tmp_path, scenes, ['geometry.gravity_backends=["floor", "upright"]'])
    for image_id, r in rows.items():
        assert r["gravity_source"] == "floor" and r["gravity_inliers"] >= 300
        angle = np.degrees(np.arccos(np.clip(np.dot(r["gravity_cam"], gt[image_id]["gravity_cam"]), -1, 1)))
        assert angle < 3.0, angle


def test_fallbacks_default_K_and_upright(tmp_path, scenes):
    _, rows, _ = _ws(tmp_path, scenes, ['geometry.intrinsics_backends=["exif", "fallback"]',
                                        'geometry.gravity_backends=["upright"]'])
    for r in rows.values():
        assert r["K_source"] == "fallback" and r["gravity_source"] == "upright"
        K = np.asarray(r["K_px"])
        assert K[0, 0] == K[1, 1] == 320 and (K[0, 2], K[1, 2]) == (159.5, 119.5)
        assert r["gravity_cam"] == [0.0, 1.0, 0.0]


def test_exif_focal_and_working_resolution(tmp_path, scenes):
    """A 2x image with EXIF (35 mm-equivalent focal) and a half-resolution depth map."""
    src = tmp_path / "src"
    (src / "images").mkdir(parents=True)
    (src / "depth").mkdir()
    im = Image.open(scenes / "images" / "000001.png").convert("RGB").resize((640, 480))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 36  # FocalLengthIn35mmFilm: 36 mm = the 36 mm film width
    im.save(src / "images" / "a.jpg", exif=exif.tobytes())
    shutil.copy(scenes / "depth" / "000001.png", src / "depth" / "a.png")
    o3 = json.loads((scenes / "omni3d.json").read_text())
    img = dict(o3["images"][0], file_path="images/a.jpg", width=640, height=480)
    o3 = {**o3, "images": [img], "annotations": [a for a in o3["annotations"] if a["image_id"] == img["id"]][:1]}
    o3["annotations"][0]["bbox2D_tight"] = [2 * v for v in o3["annotations"][0]["bbox2D_tight"]]
    o3["annotations"][0].pop("segmentation", None)
    (src / "o3.json").write_text(json.dumps(o3))
    ws = Workspace.init(tmp_path / "ws", ['geometry.intrinsics_backends=["exif", "fallback"]'])
    rep = ingest_omni3d(ws, src / "o3.json", src, depth_dir=src / "depth")
    assert rep.images_added == 1, rep.errors
    assert run_stages(ws, ["geometry"], workers=1).ok
    (r,) = ws.read("geometry").to_pylist()
    assert r["K_source"] == "exif" and r["working_scale"] == 0.5
    f_orig = 36 * np.hypot(640, 480) / np.hypot(36, 24)  # 35 mm-equivalent focal over the film diagonal
    expected = scale_intrinsics(np.array([[f_orig, 0, 319.5], [0, f_orig, 239.5], [0, 0, 1]]), 0.5, 0.5)
    np.testing.assert_allclose(r["K_px"], expected)


def test_image_without_depth_is_an_error_row(tmp_path, scenes):
    ws = Workspace.init(tmp_path / "ws")
    ingest_coco(ws, scenes / "coco.json", scenes, source="synth")
    rep = run_stages(ws, ["geometry"], workers=1)
    assert rep.ok and rep.stages[0].errors == 3
    errs = ws.query("SELECT key, kind, message FROM errors WHERE stage = 'geometry' ORDER BY key").to_pylist()
    assert {e["kind"] for e in errs} == {"no_depth"}
    assert "synth:1" in errs[0]["message"] and "000001.png" in errs[0]["message"]
    # depth arrives later from another source (Omni3D file of the same images): the stage reruns
    ingest_omni3d(ws, scenes / "omni3d.json", scenes, depth_dir=scenes / "depth")
    rep = run_stages(ws, ["geometry"], workers=1)
    assert rep.stages[0].shards_run == 1 and rep.stages[0].errors == 0
    assert len(ws.read("geometry")) == 3
