"""Implausible values never become boxes (issue 12.6): depth beyond geometry.sensor.max_depth_m and
non-real depth arrays are no measurement, the `sanity` rule fails boxes no object has, a NaN or Infinity
in one COCO box is that row's error (the rest of the file is ingested), and two categories of one name
are merged with a warning."""

from __future__ import annotations

import io
import json
import random
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from datagen.cli import app
from datagen.geometry.boxes import rot_y
from datagen.geometry.camera import project_boxes
from datagen.ingest import IngestFormatError, ingest_coco, ingest_omni3d
from datagen.ingest.depth_files import DepthError, load_depth_m, read_depth_raw
from datagen.ingest.jsonstream import NonFiniteReader
from datagen.models.base import ImageInput
from datagen.models.registry import backend_settings
from datagen.models.sensor import SensorDepth
from datagen.store import Workspace
from schemas import AnnotationRow, GeometryRow, ImageRow, RotatedCandidateRow, rows_to_table
from tests.ingest_fixtures import omni3d_dict, write_image, write_images, write_json

W, H = 32, 24


# -- depth --------------------------------------------------------------------------------------
def _omni(tmp_path: Path, maps: dict[str, np.ndarray]):
    names = sorted(maps)
    images = [(i + 1, f"{n}.png", W, H) for i, n in enumerate(names)]
    write_images(tmp_path / "images", images)
    (tmp_path / "depth").mkdir()
    for n, a in maps.items():
        np.save(tmp_path / "depth" / f"{n}.npy", a)
    ann = write_json(tmp_path / "o.json", omni3d_dict(images))
    return ann, tmp_path / "images", tmp_path / "depth"


def test_depth_beyond_max_depth_is_no_measurement(tmp_path: Path) -> None:
    part = np.full((H, W), 2.0, np.float32)
    part[:, :8] = 1e30  # a sentinel / corrupt block
    ann, images, depth = _omni(tmp_path, {"absurd": np.full((H, W), 1e30, np.float32), "part": part})
    ws = Workspace.init(tmp_path / "ws")
    report = ingest_omni3d(ws, ann, images, depth_dir=depth)
    bad = next(e for e in report.errors if e.key == "omni3d:1" and e.kind == "no_valid_depth")
    assert "geometry.sensor.max_depth_m = 1000 m" in bad.message and "absurd.npy" in bad.message
    assert [r["image_id"] for r in ws.read("images").to_pylist()] == ["omni3d:2"]

    # the sensor backend reads the far block as "no measurement" (0), the rest as measured
    row = ws.read("image_sources").to_pylist()[0]
    cfg = ws.config()
    sensor = SensorDepth(backend_settings(cfg, SensorDepth), ws)
    d = sensor.predict([ImageInput("omni3d:2", row)])[0].depth_m
    assert np.all(d[:, :8] == 0) and np.all(d[:, 8:] == 2.0)
    # a tighter limit is a setting of the backend (and so of the geometry stage's config)
    tight = ws.config(["geometry.sensor.max_depth_m=1.5"])
    d = SensorDepth(backend_settings(tight, SensorDepth), ws).predict([ImageInput("omni3d:2", row)])[0].depth_m
    assert np.all(d == 0)
    assert tight.section_hash("geometry") != cfg.section_hash("geometry")
    np.testing.assert_array_equal(np.isnan(load_depth_m(depth / "part.npy")), part > 1000)


def test_geometry_stage_never_sees_absurd_depth(tmp_path: Path) -> None:
    from datagen.engine.runner import run_stages

    depth_map = np.full((H, W), 3.0, np.float32)
    depth_map[5:9, 5:9] = 1e30
    ann, images, depth = _omni(tmp_path, {"scene": depth_map})
    ws = Workspace.init(tmp_path / "ws")
    ingest_omni3d(ws, ann, images, depth_dir=depth)
    assert run_stages(ws, ["geometry"]).ok
    g = ws.read("geometry").to_pylist()[0]
    stored = np.load(ws.abspath(g["depth_artifact"]))
    assert stored.max() == pytest.approx(3.0) and np.all(stored[5:9, 5:9] == 0)
    assert g["valid_depth_share"] == pytest.approx(1 - 16 / (W * H))


@pytest.mark.parametrize("array", [
    np.full((H, W), 2 + 1j, np.complex64),
    np.full((H, W), 2, "timedelta64[s]"),
    np.ones((H, W), bool),
], ids=["complex", "timedelta", "bool"])
def test_non_real_depth_arrays_are_refused(tmp_path: Path, array: np.ndarray) -> None:
    np.save(tmp_path / "x.npy", array)
    with pytest.raises(DepthError, match="real numbers"):
        read_depth_raw(tmp_path / "x.npy")
    ann, images, depth = _omni(tmp_path / "ws_in", {"x": array})
    ws = Workspace.init(tmp_path / "ws")
    report = ingest_omni3d(ws, ann, images, depth_dir=depth)
    assert ("omni3d:1", "undecodable_depth") in {(e.key, e.kind) for e in report.errors}
    assert report.images_added == 0


# -- the sanity rule ----------------------------------------------------------------------------
RW, RH = 640, 480
K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _rules_ws(tmp_path: Path, boxes: dict[str, tuple[tuple, tuple]]) -> Workspace:
    """One image; per annotation a candidate (center, dims) whose 2D box is its own projection."""
    ws = Workspace.init(tmp_path / "ws")
    ws.write_part("images", "ingest-b0-0.parquet", rows_to_table(ImageRow, [ImageRow(
        image_id="synth:1", file_key="k", file_path="/x.png", width=RW, height=RH, shard=0, ingest_batch="b0")]))
    ws.write_part("geometry", "geometry-000000.parquet", rows_to_table(GeometryRow, [GeometryRow(
        image_id="synth:1", shard=0, depth_artifact="a.npy", depth_backend="sensor", working_width=RW,
        working_height=RH, working_scale=1.0, K_px=K.tolist(), K_source="dataset", gravity_cam=[0, 1, 0],
        gravity_source="dataset", valid_depth_share=1.0)]))
    anns, cands = [], []
    for aid, (center, dims) in boxes.items():
        box = project_boxes(np.array([center]), np.array([dims]), rot_y(np.array([0.3])), K, (RW, RH))
        anns.append(AnnotationRow(annotation_id=aid, image_id="synth:1", shard=0, source="synth",
                                  source_annotation_id=aid, category_id="box",
                                  bbox_xyxy=[float(v) for v in box.unclipped_xyxy[0]], area=1.0, ingest_batch="b0"))
        cands.append(RotatedCandidateRow(
            candidate_id=f"{aid}|ransac_pca", annotation_id=aid, image_id="synth:1", shard=0, generator="ransac_pca",
            step="rotated", center_cam=list(center), dimensions=list(dims), R_cam=rot_y(0.3).tolist(), n_points=500,
            occlusion_ratio=0.0, loss=0.1))
    ws.write_part("annotations", "ingest-b0-0.parquet", rows_to_table(AnnotationRow, anns))
    ws.write_part("candidates_rotated", "rotate-000000.parquet", rows_to_table(RotatedCandidateRow, cands))
    return ws


def test_sanity_rule_fails_boxes_no_object_has(tmp_path: Path) -> None:
    from datagen.engine.runner import run_stages

    ws = _rules_ws(tmp_path, {
        "a:good": ((0.0, 0.0, 5.0), (1.0, 1.0, 1.0)),
        # a 1e30 m depth lifted: the same picture from 1e29 times as far, so it passes every ratio rule
        "a:huge": ((0.0, 0.0, 5e29), (1e29, 1e29, 1e29)),
        "a:flat": ((0.0, 0.0, 5.0), (1.0, 1e-7, 1.0)),
    })
    assert run_stages(ws, ["rules"]).ok
    rows = {(r["candidate_id"], r["filter"]): r for r in ws.query("SELECT * FROM filter_results").to_pylist()}
    huge = rows[("a:huge|ransac_pca", "sanity")]
    assert not huge["passed"] and huge["value"] == pytest.approx(1e29) and huge["bound"] == "[0.0001, 1000] m"
    assert huge["reason"] == "box size is absurd for any object"
    others = [f for (c, f), r in rows.items() if c == "a:huge|ransac_pca" and f != "sanity"]
    assert others and all(rows[("a:huge|ransac_pca", f)]["passed"] for f in others)  # nothing else catches it
    flat = rows[("a:flat|ransac_pca", "sanity")]
    assert not flat["passed"] and flat["value"] == pytest.approx(1e-7)
    good = rows[("a:good|ransac_pca", "sanity")]
    assert good["passed"] and good["value"] == pytest.approx(1.0) and good["reason"] is None
    st = {r["annotation_id"]: r for r in ws.query("SELECT * FROM annotation_status").to_pylist()}
    assert st["a:huge"]["ignore3D"] == 1 and st["a:huge"]["reasons"] == ["sanity"]
    assert st["a:good"]["ignore3D"] == 0
    # the bound is a setting like the other rules'
    assert run_stages(ws, ["rules"], ["rules.sanity_max_size_m=1e30"]).ok
    assert ws.query("SELECT passed FROM filter_results WHERE candidate_id = 'a:huge|ransac_pca' "
                    "AND filter = 'sanity'").to_pylist() == [{"passed": True}]


# -- NaN / Infinity in the JSON -------------------------------------------------------------------
def _nan_file(tmp_path: Path) -> tuple[Path, Path]:
    images = write_images(tmp_path / "images", [(1, "a.png", 64, 48)])
    d = {
        "images": [{"id": 1, "file_name": "a.png", "width": 64, "height": 48}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 10, 10]},
            {"id": 2, "image_id": 1, "category_id": 1, "bbox": [1, float("nan"), 10, 10]},
            {"id": 3, "image_id": 1, "category_id": 1, "bbox": [2, 2, float("inf"), 10]},
            {"id": 4, "image_id": 1, "category_id": 1, "bbox": [3, 3, 10, 10], "area": float("-inf")},
            {"id": 5, "image_id": 1, "category_id": 2, "bbox": [4, 4, 10, 10],
             "segmentation": {"counts": "NaN, [NaN] :Infinity}", "size": [48, 64]}, "iscrowd": 1},
        ],
        # strings that hold the words stay strings
        "categories": [{"id": 1, "name": "NaN, Infinity"}, {"id": 2, "name": "x\\\" NaN ]"}],
    }
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(d))  # Python's json writes NaN, Infinity, -Infinity
    assert "NaN]" not in path.read_text().split('"annotations"')[0] and ", NaN, " in path.read_text()
    return path, images


def test_nan_in_one_bbox_is_that_rows_error(tmp_path: Path) -> None:
    path, images = _nan_file(tmp_path)
    ws = Workspace.init(tmp_path / "ws")
    report = ingest_coco(ws, path, images, "coco", no_masks=True)
    errors = {e.key: e for e in report.errors}
    assert set(errors) == {"coco:2", "coco:3"}
    for key, word in (("coco:2", "NaN"), ("coco:3", "Infinity")):
        e = errors[key]
        assert e.kind == "invalid_bbox" and str(path) in e.message and f"annotation {key[5:]} " in e.message
        assert f"holds {word}" in e.message, e.message
    assert "[1, NaN, 10, 10]" in errors["coco:2"].message
    anns = {a["annotation_id"]: a for a in ws.read("annotations").to_pylist()}
    assert set(anns) == {"coco:1", "coco:4", "coco:5"}
    assert anns["coco:4"]["area"] == pytest.approx(100.0)  # a non-finite area falls back to the box's
    names = {r["source_name"] for r in ws.read("category_sources").to_pylist()}
    assert names == {"NaN, Infinity", 'x\\" NaN ]'}


def _random_doc(rng: random.Random, depth: int = 0):
    """A JSON-able value mixing NaN/Infinity floats with strings full of quotes, backslashes and the words."""
    kind = rng.randrange(6 if depth < 3 else 3)
    if kind == 0:
        return rng.choice([float("nan"), float("inf"), -float("inf"), 1.5, -2, 0])
    if kind == 1:
        return _random_str(rng)
    if kind == 2:
        return rng.choice([True, None, 12345])
    if kind in (3, 4):
        return [_random_doc(rng, depth + 1) for _ in range(rng.randrange(5))]
    return {_random_str(rng): _random_doc(rng, depth + 1) for _ in range(3)}


def _random_str(rng: random.Random) -> str:
    return "".join(rng.choice(['"', "\\", "NaN", "Infinity", "-", "x", " ", ",", "]", "\\\"", "é"])
                   for _ in range(rng.randrange(12)))


def _as_strings(v):
    if isinstance(v, float) and not np.isfinite(v):
        return "NaN" if np.isnan(v) else ("Infinity" if v > 0 else "-Infinity")
    if isinstance(v, list):
        return [_as_strings(x) for x in v]
    if isinstance(v, dict):
        return {k: _as_strings(x) for k, x in v.items()}
    return v


def test_nan_reader_leaves_strings_alone_at_any_read_size() -> None:
    rng = random.Random(0)
    for _ in range(400):
        doc = {"a": [_random_doc(rng) for _ in range(8)]}
        raw = json.dumps(doc, ensure_ascii=rng.random() < 0.5).encode()
        reader = NonFiniteReader(io.BytesIO(raw))
        out = bytearray()
        while chunk := reader.read(rng.choice([rng.randint(1, 40), 1 << 16])):
            out += chunk
        assert json.loads(bytes(out)) == _as_strings(doc), raw
        assert len(out) == len(raw) + 2 * len(reader.inserted)


def test_parse_error_after_a_nan_names_the_files_byte(tmp_path: Path) -> None:
    images = write_images(tmp_path / "images", [(1, "a.png", 64, 48)])
    text = json.dumps({"images": [{"id": 1, "file_name": "a.png", "width": 64, "height": 48}],
                       "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, float("nan"), 5, 5]}],
                       "categories": [{"id": 1, "name": "cup"}]})
    text = text.replace('"categories"', '#"categories"')
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(IngestFormatError, match=rf"not valid JSON at byte {text.index('#')} "):
        ingest_coco(Workspace.init(tmp_path / "ws"), path, images, "coco")
    # a NaN where no value can stand is named as such
    path.write_text('{"images": [], NaN: 1}')
    with pytest.raises(IngestFormatError, match=r"NaN at byte 15, where JSON allows no value"):
        ingest_coco(Workspace.init(tmp_path / "ws2"), path, images, "coco")


# -- duplicate category names -----------------------------------------------------------------------
def test_two_categories_of_one_name_are_merged_with_a_warning(tmp_path: Path) -> None:
    write_image(tmp_path / "images" / "a.png", 64, 48, seed=1)
    d = {"images": [{"id": 1, "file_name": "a.png", "width": 64, "height": 48}],
         "annotations": [{"id": 1, "image_id": 1, "category_id": 5, "bbox": [1, 1, 5, 5]},
                         {"id": 2, "image_id": 1, "category_id": 62, "bbox": [20, 20, 5, 5]}],
         "categories": [{"id": 5, "name": "chair"}, {"id": 62, "name": "Chair "}, {"id": 7, "name": "desk"}]}
    path = write_json(tmp_path / "a.json", d)
    ws = Workspace.init(tmp_path / "ws")
    report = ingest_coco(ws, path, tmp_path / "images", "coco")
    assert len(report.warnings) == 1
    w = report.warnings[0]
    assert str(path) in w and "5 ('chair')" in w and "62 ('Chair ')" in w and "'chair'" in w and "merged" in w
    assert {a["category_id"] for a in ws.read("annotations").to_pylist()} == {"chair"}
    r = CliRunner().invoke(app, ["ingest", "coco", "-w", str(tmp_path / "ws2"), str(path), "--images",
                                 str(tmp_path / "images")], catch_exceptions=False) if Workspace.init(
        tmp_path / "ws2") else None
    assert r.exit_code == 0 and "warning:" in r.stderr and "62 ('Chair ')" in r.stderr
