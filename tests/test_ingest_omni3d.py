"""Ingest of Omni3D-format files: intrinsics, gravity, ground-truth 3D boxes and depth maps."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen.ingest import IngestFormatError, ingest_coco, ingest_omni3d
from datagen.ingest.depth_files import load_depth_m
from datagen.store import Workspace
from tests.ingest_fixtures import coco_dict, omni3d_dict, write_image, write_images, write_json

W, H = 64, 48
GOOD = [(1, "scene/a.png", W, H), (2, "scene/b.png", W, H), (3, "scene/c.png", W, H)]
BAD = [(4, "scene/d.png", W, H), (5, "scene/e.png", W, H), (6, "scene/f.png", W, H)]


def _depth_files(depth_dir: Path) -> dict[str, np.ndarray]:
    """One depth map per format, plus three bad ones. Returns the expected metres per stem."""
    depth_dir.mkdir(parents=True)
    ramp = np.linspace(0.5, 5.0, W * H, dtype=np.float32).reshape(H, W)
    png = np.round(ramp * 1000).astype(np.uint16)
    png[:4] = 0  # no measurement
    cv2.imwrite(str(depth_dir / "a.png"), png)
    np.savez(depth_dir / "b.npz", depth=ramp * 1000.0)  # millimetres
    sparse = np.full((H, W), np.nan, dtype=np.float32)
    sparse[::7, ::5] = 2.5  # LiDAR-like: mostly unmeasured, still valid
    (depth_dir / "scene").mkdir()
    np.save(depth_dir / "scene" / "c.npy", sparse)  # found by relative path
    np.save(depth_dir / "d.npy", np.ones((H + 1, W), np.float32))
    bad = ramp.copy()
    bad[5, 5] = -1.0
    np.save(depth_dir / "e.npy", bad)
    np.save(depth_dir / "f.npy", np.zeros((H, W), np.float32))
    a = png.astype(np.float32) * 0.001
    a[a == 0] = np.nan
    return {"a": a, "b": ramp, "c": sparse}


@pytest.fixture()
def omni(tmp_path: Path):
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images", GOOD + BAD)
    expected = _depth_files(tmp_path / "depth")
    ann = write_json(tmp_path / "omni3d.json", omni3d_dict(GOOD + BAD))
    return ws, ann, images, tmp_path / "depth", expected


def test_omni3d_rows_K_boxes_and_depth(omni) -> None:
    ws, ann, images, depth_dir, expected = omni
    report = ingest_omni3d(ws, ann, images, depth_dir=depth_dir)
    assert report.committed and report.images_added == 3 and report.annotations_added == 6

    assert {r["image_id"] for r in ws.read("images").to_pylist()} == {"omni3d:1", "omni3d:2", "omni3d:3"}
    # Camera and depth facts are per source (a later source can bring them for an existing image).
    imgs = {r["image_id"]: r for r in ws.read("image_sources").to_pylist()}
    assert set(imgs) == {"omni3d:1", "omni3d:2", "omni3d:3"}
    for r in imgs.values():
        assert r["K_px"] == [[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]]
        assert r["gravity_cam"] == [0.0, 1.0, 0.0]  # normalised
        assert Path(r["depth_path"]).is_absolute()
    assert Path(imgs["omni3d:1"]["depth_path"]).name == "a.png" and imgs["omni3d:1"]["depth_scale"] == 0.001
    assert Path(imgs["omni3d:2"]["depth_path"]).name == "b.npz" and imgs["omni3d:2"]["depth_scale"] == 0.001
    assert imgs["omni3d:3"]["depth_path"] == str(depth_dir / "scene" / "c.npy")
    assert imgs["omni3d:3"]["depth_scale"] == 1.0
    for sid, stem in ((1, "a"), (2, "b"), (3, "c")):
        r = imgs[f"omni3d:{sid}"]
        got = load_depth_m(Path(r["depth_path"]))
        np.testing.assert_allclose(got, expected[stem], rtol=1e-6, equal_nan=True)

    anns = {a["annotation_id"]: a for a in ws.read("annotations").to_pylist()}
    chair = anns["omni3d:1000"]
    assert chair["bbox_xyxy"] == [2.0, 3.0, 20.0, 25.0]  # tight box
    assert chair["category_id"] == "chair" and chair["image_id"] == "omni3d:1"
    g = chair["gt_box3d"]
    assert g["center_cam"] == [0.1, 0.2, 3.0] and g["dimensions"] == [0.5, 0.9, 0.6]
    assert g["R_cam"] == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    assert g["valid3D"] is True and g["visibility"] == 0.9
    table = anns["omni3d:2000"]
    assert table["bbox_xyxy"] == [5.0, 5.0, 64.0, 30.0]  # tight unknown: the truncated projection
    assert table["gt_box3d"]["visibility"] is None  # -1 = unknown

    # bad depth maps skip their image (and its annotations) with a message naming the problem
    kinds = {(e.key, e.kind): e.message for e in report.errors}
    assert (
        "49" in kinds[("omni3d:4", "depth_size_mismatch")]
        and "64x48" in kinds[("omni3d:4", "depth_size_mismatch")]
    )
    assert "negative" in kinds[("omni3d:5", "negative_depth")]
    assert "no valid measurement" in kinds[("omni3d:6", "no_valid_depth")]
    assert {k for k in kinds if k[1] == "image_skipped"} == {
        (f"omni3d:{a}", "image_skipped") for a in (1003, 1004, 1005, 2003, 2004, 2005)
    }
    assert report.rows_skipped == 9

    objs = ws.query("SELECT annotation_id, gt_box3d FROM objects ORDER BY annotation_id").to_pylist()
    assert len(objs) == 6 and all(o["gt_box3d"] is not None for o in objs)


def test_omni3d_without_depth_dir_and_linking_with_coco(tmp_path: Path) -> None:
    """A COCO file on the same images links to the Omni3D boxes; the objects view then carries the
    Omni3D 3D box for the COCO annotation's object, whichever came first."""
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images", GOOD)
    ingest_omni3d(ws, write_json(tmp_path / "o.json", omni3d_dict(GOOD)), images, source="synth")
    coco = {
        "images": [{"id": 1, "file_name": "scene/a.png", "width": W, "height": H}],
        "annotations": [{"id": 7, "image_id": 1, "category_id": 3, "bbox": [2, 3, 18, 22], "area": 300}],
        "categories": [{"id": 3, "name": "Chair"}],
    }
    r = ingest_coco(ws, write_json(tmp_path / "c.json", coco), images, "coco")
    assert r.annotations_linked == 1
    assert len(ws.read("images").to_pylist()) == 3
    assert all(i["depth_path"] is None for i in ws.read("image_sources").to_pylist())
    a = {x["annotation_id"]: x for x in ws.read("annotations").to_pylist()}
    assert a["coco:7"]["image_id"] == "synth:1" and a["coco:7"]["link_to"] == "synth:1000"
    obj = ws.query("SELECT * FROM objects WHERE annotation_id = 'synth:1000'").to_pylist()[0]
    assert obj["linked_ids"] == ["coco:7"]


def test_omni3d_linked_box_fills_coco_object(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images", GOOD)
    coco = {
        "images": [{"id": 1, "file_name": "scene/a.png", "width": W, "height": H}],
        "annotations": [{"id": 7, "image_id": 1, "category_id": 3, "bbox": [2, 3, 18, 22], "area": 300}],
        "categories": [{"id": 3, "name": "chair"}],
    }
    ingest_coco(ws, write_json(tmp_path / "c.json", coco), images, "coco")
    ingest_omni3d(ws, write_json(tmp_path / "o.json", omni3d_dict(GOOD)), images)
    obj = ws.query("SELECT * FROM objects WHERE annotation_id = 'coco:7'").to_pylist()[0]
    assert obj["gt_box3d"]["center_cam"] == [0.1, 0.2, 3.0]
    assert obj["linked_ids"] == ["omni3d:1000"]


def test_omni3d_bad_K_and_format(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images", GOOD)
    d = omni3d_dict(GOOD)
    d["images"][0]["K"] = [[0, 0, 1], [0, 1, 0]]
    report = ingest_omni3d(ws, write_json(tmp_path / "o.json", d), images)
    assert ("omni3d:1", "invalid_K") in {(e.key, e.kind) for e in report.errors}
    assert report.images_added == 2

    # a COCO file is not an Omni3D file
    write_image(tmp_path / "images2" / "000000000001.png", 64, 48, seed=1)
    ws2 = Workspace.init(tmp_path / "ws2")
    with pytest.raises(IngestFormatError, match="file_path"):
        ingest_omni3d(ws2, write_json(tmp_path / "coco.json", coco_dict()), tmp_path / "images2")
    assert not [p for p in ws2.parts("images")] and list(ws2.tmp_dir.iterdir()) == []
