"""Bad input: files that are not COCO JSON (nothing written) and bad rows (error rows, skipped)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from datagen.ingest import IngestFormatError, ingest_coco
from datagen.store import Workspace
from tests.ingest_fixtures import (
    coco_dict,
    compressed_rle,
    omni3d_dict,
    rect_mask,
    write_image,
    write_images,
    write_json,
)


def data_parts(ws: Workspace) -> list[Path]:
    return sorted(
        p for d in ws.tables_dir.iterdir() for p in d.glob("*.parquet") if p.name != "_schema.parquet"
    )


def assert_nothing_written(ws: Workspace) -> None:
    assert data_parts(ws) == []
    assert list(ws.tmp_dir.iterdir()) == []


def _coco_text() -> str:
    return json.dumps(coco_dict())


FORMAT_CASES = {
    "truncated": lambda: _coco_text()[: len(_coco_text()) // 2],
    "not_json": lambda: "this is not json at all",
    "json_list": lambda: json.dumps([coco_dict()]),
    "empty": lambda: "",
    "no_arrays": lambda: json.dumps({"foo": 1}),
    "syntax_error": lambda: _coco_text().replace('"annotations"', '#"annotations"'),
    "omni3d_file": lambda: json.dumps(omni3d_dict([(1, "a.png", 64, 48)])).replace("category_id", "cat"),
    "items_not_objects": lambda: json.dumps({**coco_dict(), "annotations": [1, 2, 3]}),
}


@pytest.mark.parametrize("case", sorted(FORMAT_CASES))
def test_format_errors_write_nothing(tmp_path: Path, case: str) -> None:
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images")
    text = FORMAT_CASES[case]()
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(IngestFormatError) as ei:
        ingest_coco(ws, path, images, "coco")
    msg = str(ei.value)
    assert str(path) in msg
    if case in ("truncated", "empty"):
        assert f"byte {len(text)}" in msg and "truncated" in msg or "empty" in msg
    elif case == "syntax_error":
        assert f"byte {text.index('#')} " in msg
    elif case == "not_json":
        assert re.search(r"byte \d+", msg) and "not valid JSON" in msg
    elif case == "json_list":
        assert "array" in msg
    elif case == "items_not_objects":
        assert "annotations[0]" in msg
    assert_nothing_written(ws)
    # and the workspace still takes a good file afterwards
    good = ingest_coco(ws, write_json(tmp_path / "coco.json", coco_dict()), images, "coco")
    assert good.annotations_added == 5


def _bad_rows_file(tmp_path: Path) -> tuple[Path, Path]:
    images = tmp_path / "images"
    write_image(images / "good.png", 64, 48, seed=1)
    write_image(images / "good2.png", 64, 48, seed=6)
    (images / "copy_of_good.png").write_bytes((images / "good.png").read_bytes())
    (images / "garbage.png").write_bytes(b"\x89PNG not really an image")
    write_image(images / "small.png", 30, 30, seed=4)
    poly = [4, 4, 20, 4, 20, 20]
    d = {
        "images": [
            {"id": 1, "file_name": "good.png", "width": 64, "height": 48},
            {"id": 2, "file_name": "missing.png", "width": 64, "height": 48},
            {"id": 3, "file_name": "garbage.png", "width": 64, "height": 48},
            {"id": 4, "file_name": "small.png", "width": 40, "height": 40},
            {"id": 1, "file_name": "good2.png", "width": 64, "height": 48},
            {"id": 6, "file_name": "copy_of_good.png", "width": 64, "height": 48},
        ],
        "annotations": [
            {"id": 10, "image_id": 1, "category_id": 1, "bbox": [1, 1, 10, 10], "segmentation": [poly]},
            {"id": 11, "image_id": 2, "category_id": 1, "bbox": [1, 1, 10, 10]},
            {"id": 12, "image_id": 1, "category_id": 1, "bbox": [60, 1, 20, 10]},
            {"id": 13, "image_id": 1, "category_id": 1, "bbox": [-0.5, 2, 64.8, 10]},
            {"id": 14, "image_id": 1, "category_id": 1, "bbox": [5, 5, 0, 10]},
            {
                "id": 15,
                "image_id": 1,
                "category_id": 1,
                "bbox": [1, 1, 10, 10],
                "segmentation": [[1, 1, 5, 5]],
            },
            {
                "id": 16,
                "image_id": 1,
                "category_id": 1,
                "bbox": [1, 1, 10, 10],
                "segmentation": [[1, 1, 5, 5, 9]],
            },
            {
                "id": 17,
                "image_id": 1,
                "category_id": 1,
                "bbox": [1, 1, 10, 10],
                "iscrowd": 1,
                "segmentation": {"counts": [100, 20, 5], "size": [48, 64]},
            },
            {"id": 18, "image_id": 1, "category_id": 999, "bbox": [1, 1, 10, 10]},
            {"id": 19, "image_id": 1, "category_id": 1, "bbox": [2, 2, 10, 10]},
            {"id": 19, "image_id": 1, "category_id": 1, "bbox": [3, 3, 10, 10]},
            {"id": 20, "image_id": 12345, "category_id": 1, "bbox": [1, 1, 10, 10]},
            {"id": 21, "image_id": 1, "category_id": 1, "bbox": [1, 1, "x", 10]},
            {
                "id": 22,
                "image_id": 1,
                "category_id": 1,
                "bbox": [1, 1, 10, 10],
                "segmentation": {
                    "counts": compressed_rle(rect_mask(40, 40, 1, 1, 5, 5))["counts"],
                    "size": [40, 40],
                },
            },
            {"id": 23, "image_id": 6, "category_id": 1, "bbox": [1, 1, 10, 10]},
        ],
        "categories": [{"id": 1, "name": "person"}],
    }
    return write_json(tmp_path / "bad_rows.json", d), images


EXPECTED = {
    # key: (kind, words the message must hold)
    "coco:2": ("missing_image_file", ["missing.png", "not found"]),
    "coco:3": ("undecodable_image", ["garbage.png"]),
    "coco:4": ("image_size_mismatch", ["30x30", "40x40"]),
    "coco:1": ("duplicate_image_id", ["more than once"]),
    "coco:11": ("image_skipped", ["image 2"]),
    "coco:12": ("bbox_outside_image", ["outside", "64x48"]),
    "coco:14": ("zero_area_bbox", ["zero area"]),
    "coco:15": ("invalid_mask", ["4 coordinates"]),
    "coco:16": ("invalid_mask", ["5 coordinates"]),
    "coco:17": ("invalid_mask", ["sum to 125", "3072"]),
    "coco:18": ("unknown_category", ["999"]),
    "coco:19": ("duplicate_annotation_id", ["more than once"]),
    "coco:20": ("unknown_image", ["12345"]),
    "coco:21": ("invalid_bbox", ["non-numeric"]),
    "coco:22": ("invalid_mask", ["differs from the image size"]),
    "coco:6": ("duplicate_image_file", ["same file as image 1"]),
    "coco:23": ("image_skipped", ["image 6"]),
}


def test_bad_rows_are_reported_and_skipped(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws")
    path, images = _bad_rows_file(tmp_path)
    report = ingest_coco(ws, path, images, "coco")
    assert report.committed
    got = {(e.key, e.kind): e for e in report.errors}
    assert {(k, v[0]) for k, v in EXPECTED.items()} == set(got)
    for key, (kind, words) in EXPECTED.items():
        e = got[(key, kind)]
        assert e.stage == "ingest" and e.file == str(path)
        assert str(path) in e.message
        sid = key.split(":")[1]
        assert re.search(rf"\b{sid}\b", e.message), e.message
        for w in words:
            assert w in e.message, (key, e.message)
    assert report.rows_skipped == len(EXPECTED)

    # the good rows landed
    anns = {a["annotation_id"]: a for a in ws.read("annotations").to_pylist()}
    assert set(anns) == {"coco:10", "coco:13", "coco:19"}
    assert anns["coco:13"]["bbox_xyxy"] == [-0.5, 1.5, 63.5, 11.5]  # within 1 px slack: clipped (then -0.5)
    assert anns["coco:19"]["bbox_xyxy"] == [1.5, 1.5, 11.5, 11.5]  # first of the duplicates
    assert [r["image_id"] for r in ws.read("images").to_pylist()] == ["coco:1"]

    # errors are committed to the errors table as one part named after the batch
    table = ws.read("errors").to_pylist()
    assert {(r["key"], r["kind"]) for r in table} == set(got)
    assert all(r["stage"] == "ingest" and r["file"] == str(path) for r in table)
    assert [p.name for p in ws.parts("errors")] == [f"ingest-{report.batch}.parquet"]
    batch = ws.read("ingest_batches").to_pylist()[0]
    assert batch["rows_skipped"] == len(EXPECTED)

    # the same file again: nothing new, nothing committed
    again = ingest_coco(ws, path, images, "coco")
    assert again.batch is None and again.rows_skipped == len(EXPECTED)
    assert len(ws.read("errors")) == len(EXPECTED)


def test_full_verification_decodes_images(tmp_path: Path) -> None:
    images = tmp_path / "images"
    p = write_image(images / "cut.png", 64, 48, seed=3)
    p.write_bytes(p.read_bytes()[:-200])  # header intact, pixel data cut short
    write_image(images / "ok.png", 64, 48, seed=4)
    d = {
        "images": [
            {"id": 1, "file_name": "cut.png", "width": 64, "height": 48},
            {"id": 2, "file_name": "ok.png", "width": 64, "height": 48},
        ],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5]}],
        "categories": [{"id": 1, "name": "cat"}],
    }
    path = write_json(tmp_path / "a.json", d)
    ws = Workspace.init(tmp_path / "ws_header")
    assert ingest_coco(ws, path, images, "coco").rows_skipped == 0  # header mode: the size is readable

    ws = Workspace.init(tmp_path / "ws_full")
    report = ingest_coco(ws, path, images, "coco", config=ws.config(["ingest.verify_images=full"]))
    kinds = {(e.key, e.kind) for e in report.errors}
    assert kinds == {("coco:1", "undecodable_image"), ("coco:1", "image_skipped")}
    assert "decode" in next(e.message for e in report.errors if e.kind == "undecodable_image")
    assert [r["image_id"] for r in ws.read("images").to_pylist()] == ["coco:2"]


def test_all_rows_bad_still_commits_errors(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws")
    d = {
        "images": [{"id": 1, "file_name": "nope.png", "width": 10, "height": 10}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5]}],
        "categories": [{"id": 1, "name": "cat"}],
    }
    report = ingest_coco(ws, write_json(tmp_path / "a.json", d), tmp_path, "coco")
    assert report.committed and report.images_added == 0 and report.annotations_added == 0
    assert report.rows_skipped == 2
    assert len(ws.read("errors")) == 2 and len(ws.read("ingest_batches")) == 1


def test_unknown_source_is_refused(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws")
    with pytest.raises(ValueError, match="source"):
        ingest_coco(ws, tmp_path / "x.json", tmp_path, "imagenet")
    with pytest.raises(ValueError, match="source"):
        ingest_coco(ws, tmp_path / "x.json", tmp_path, "omni3d")


def test_annotation_id_reused_on_another_image_is_an_error(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images")
    ingest_coco(ws, write_json(tmp_path / "train.json", coco_dict()), images, "coco")
    write_image(images / "val.png", 32, 32, seed=77)
    val = {
        "images": [{"id": 900, "file_name": "val.png", "width": 32, "height": 32}],
        "annotations": [
            {"id": 101, "image_id": 900, "category_id": 1, "bbox": [1, 1, 5, 5]},
            {"id": 901, "image_id": 900, "category_id": 1, "bbox": [2, 2, 5, 5]},
        ],
        "categories": [{"id": 1, "name": "person"}],
    }
    report = ingest_coco(ws, write_json(tmp_path / "val.json", val), images, "coco", split="val")
    assert [(e.key, e.kind) for e in report.errors] == [("coco:101", "annotation_id_conflict")]
    assert "coco:1" in report.errors[0].message and "coco:900" in report.errors[0].message
    assert report.annotations_added == 1
