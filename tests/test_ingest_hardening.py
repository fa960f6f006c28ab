"""Image paths from an annotation file (issue 12.3): confined to --images, and one message for a missing
or an unreadable image."""

from __future__ import annotations

from pathlib import Path

from datagen.ingest import ingest_coco, ingest_omni3d
from datagen.store import Workspace
from tests.ingest_fixtures import omni3d_dict, write_image, write_json


def _coco(images: list[dict], annotations: list[dict] | None = None, categories: list[dict] | None = None) -> dict:
    return {
        "images": images,
        "annotations": annotations if annotations is not None else [
            {"id": 100 + im["id"], "image_id": im["id"], "category_id": 1, "bbox": [1, 1, 5, 5]} for im in images],
        "categories": categories or [{"id": 1, "name": "cup"}],
    }


# -- 12.3: image paths ----------------------------------------------------------------------------
def test_image_names_cannot_leave_the_images_folder(tmp_path: Path) -> None:
    images = tmp_path / "data" / "images"
    write_image(images / "good.png", 32, 24, seed=1)
    write_image(images / "sub" / "nested.png", 32, 24, seed=2)
    secret = write_image(tmp_path / "data" / "outside" / "x.png", 32, 24, seed=3)
    d = _coco([
        {"id": 1, "file_name": "good.png", "width": 32, "height": 24},
        {"id": 2, "file_name": "../outside/x.png", "width": 32, "height": 24},
        {"id": 3, "file_name": str(secret), "width": 32, "height": 24},
        {"id": 4, "file_name": "sub/../sub/nested.png", "width": 32, "height": 24},  # stays inside: fine
        {"id": 5, "file_name": "sub/../../outside/x.png", "width": 32, "height": 24},
        # LVIS-style: no file_name, the folder comes from the URL
        {"id": 6, "coco_url": "http://x/../../outside/x.png", "width": 32, "height": 24},
    ])
    ws = Workspace.init(tmp_path / "ws")
    report = ingest_coco(ws, write_json(tmp_path / "a.json", d), images, "coco")
    kinds = {e.key: e.kind for e in report.errors if e.kind != "image_skipped"}
    assert kinds == {"coco:2": "image_path_outside_root", "coco:3": "image_path_outside_root",
                     "coco:5": "image_path_outside_root", "coco:6": "missing_image_file"}
    msg = next(e.message for e in report.errors if e.key == "coco:2" and e.kind == "image_path_outside_root")
    assert "../outside/x.png" in msg and str(images) in msg and "--images" in msg
    assert sorted(r["image_id"] for r in ws.read("images").to_pylist()) == ["coco:1", "coco:4"]
    assert sorted(a["annotation_id"] for a in ws.read("annotations").to_pylist()) == ["coco:101", "coco:104"]
    # the file outside was never the image of a row
    assert str(secret) not in {r["file_path"] for r in ws.read("images").to_pylist()}


def test_omni3d_file_path_and_depth_lookup_are_confined(tmp_path: Path) -> None:
    images = tmp_path / "images"
    write_image(images / "a.png", 32, 24, seed=1)
    write_image(tmp_path / "b.png", 32, 24, seed=2)
    d = omni3d_dict([(1, "a.png", 32, 24), (2, "../b.png", 32, 24)])
    ws = Workspace.init(tmp_path / "ws")
    report = ingest_omni3d(ws, write_json(tmp_path / "o.json", d), images, depth_dir=tmp_path / "depth")
    assert ("omni3d:2", "image_path_outside_root") in {(e.key, e.kind) for e in report.errors}
    assert [r["image_id"] for r in ws.read("images").to_pylist()] == ["omni3d:1"]


def test_missing_and_unreadable_images_read_the_same(tmp_path: Path) -> None:
    images = tmp_path / "images"
    write_image(images / "good.png", 32, 24, seed=1)
    (images / "dir.png").mkdir()  # exists, cannot be read as a file (root reads any chmod-000 file)
    d = _coco([
        {"id": 1, "file_name": "good.png", "width": 32, "height": 24},
        {"id": 2, "file_name": "missing.png", "width": 32, "height": 24},
        {"id": 3, "file_name": "dir.png", "width": 32, "height": 24},
        {"id": 4, "file_name": "nul\x00.png", "width": 32, "height": 24},
    ])
    ws = Workspace.init(tmp_path / "ws")
    report = ingest_coco(ws, write_json(tmp_path / "a.json", d), images, "coco")
    got = {e.key: e for e in report.errors if e.kind != "image_skipped"}
    assert {k: e.kind for k, e in got.items()} == dict.fromkeys(("coco:2", "coco:3", "coco:4"), "missing_image_file")
    texts = {k: e.message.replace(str(images), "DIR") for k, e in got.items()}
    assert texts["coco:2"].replace("2 (missing.png)", "N").replace("missing.png", "F") == \
        texts["coco:3"].replace("3 (dir.png)", "N").replace("dir.png", "F")
    assert "not found or not readable" in texts["coco:2"]
    assert report.images_added == 1
