"""The Omni3D export read by other tools: as a COCO detection file (pycocotools' COCOeval "bbox") and
as Parquet under the explicit Arrow schemas of schemas/omni3d.py, on the session's synthetic workspace."""

from __future__ import annotations

import contextlib
import io
import json
import shutil

import numpy as np
import pytest


def _loader_box_xyxy(a: dict) -> list[float]:
    """The box Omni3D's / WildDet3D's loader uses, written out from the JSON fields (independent of the
    exporter): bbox2D_trunc unless all four are -1, else bbox2D_proj if x1 != -1, else bbox2D_tight."""
    if not all(v == -1 for v in a["bbox2D_trunc"]):
        return a["bbox2D_trunc"]
    if a["bbox2D_proj"][0] != -1:
        return a["bbox2D_proj"]
    return a["bbox2D_tight"]


def test_export_is_a_coco_detection_file(workspaces, tmp_path):
    pytest.importorskip("pycocotools")
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    from datagen.export.omni3d import export_split

    export_split(workspaces["masks"], "all", tmp_path, depth=False)
    path = tmp_path / "all.json"
    anns = json.loads(path.read_text())["annotations"]
    dets = []
    n_trunc = n_tight = 0
    for a in anns:
        x1, y1, x2, y2 = _loader_box_xyxy(a)
        n_trunc += a["valid3D"] and _loader_box_xyxy(a) is a["bbox2D_trunc"]
        n_tight += not a["valid3D"] and _loader_box_xyxy(a) is a["bbox2D_tight"]
        np.testing.assert_allclose(a["bbox"], [x1, y1, x2 - x1, y2 - y1], rtol=0, atol=1e-9)
        assert a["area"] == pytest.approx((x2 - x1) * (y2 - y1)) and a["area"] > 0
        assert a["iscrowd"] in (0, 1)
        dets.append({"image_id": a["image_id"], "category_id": a["category_id"], "score": 1.0,
                     "bbox": [x1, y1, x2 - x1, y2 - y1]})
    # Lifted boxes use their truncated projection, unlifted ones their annotated box.
    assert n_trunc > 0 and n_tight > 0
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(path))
        ev = COCOeval(gt, gt.loadRes(dets), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    assert len(gt.getAnnIds()) == len(anns) and len(gt.getImgIds()) > 1
    assert ev.stats[0] == pytest.approx(1.0) and ev.stats[1] == pytest.approx(1.0)  # AP, AP50


def test_export_parquet_has_the_schema_and_a_later_batch_with_values(workspaces, tmp_path, monkeypatch):
    """Small batches: the first holds no human rating (human_quality all null), a later one does. The
    writer's schema comes from the pydantic models, not from the first batch, so both are written."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    import datagen.export.omni3d as exporter
    from datagen.store import Workspace
    from schemas import SelectionHumanRow, rows_to_table

    shutil.copytree(workspaces["masks"].root, tmp_path / "ws")
    ws = Workspace.open(tmp_path / "ws")
    last = ws.query("SELECT annotation_id, candidate_id FROM selected WHERE candidate_id IS NOT NULL "
                    "ORDER BY annotation_id DESC LIMIT 1").to_pylist()[0]
    ws.write_part("selections_human", "human-test.parquet", rows_to_table(SelectionHumanRow, [SelectionHumanRow(
        annotation_id=last["annotation_id"], candidate_id=last["candidate_id"], method="human",
        quality="good_fit")]))
    monkeypatch.setattr(exporter, "BATCH", 4)
    monkeypatch.setattr(exporter, "ANN_CHUNK", 16)
    rep = exporter.export_split(ws, "all", tmp_path / "p", fmt="parquet", depth=False)
    folder = tmp_path / "p" / "all"
    t = pq.read_table(folder / "annotations.parquet")
    assert t.num_rows == rep.annotations > 2 * 16  # several chunks of several batches
    quality = dict(zip(t["datagen_id"].to_pylist(), t["human_quality"].to_pylist(), strict=True))
    assert quality[last["annotation_id"]] == "good_fit"
    assert sum(q is not None for q in quality.values()) == 1

    from schemas import arrow_schema
    from schemas.omni3d import Omni3DAnnotation, Omni3DCategory, Omni3DImage

    assert t.schema.field("human_quality").type == pa.string()
    for name, model in (("annotations", Omni3DAnnotation), ("images", Omni3DImage),
                        ("categories", Omni3DCategory)):
        schema = pq.read_schema(folder / f"{name}.parquet")
        assert schema.remove_metadata().equals(arrow_schema(model).remove_metadata()), name


def test_loader_ignore_reasons_batch_equals_one_by_one():
    """The exporter checks a batch at once; each row's reasons are those of the loaders' is_ignore."""
    from schemas.omni3d import omni3d_ignore_reasons, omni3d_ignore_reasons_many

    base = {"valid3D": True, "behind_camera": False, "dimensions": [1.0, 1.0, 1.0], "center_cam": [0.0, 0.0, 5.0],
            "bbox2D_tight": [10.0, 10.0, 60.0, 110.0], "bbox2D_proj": [0.0, 0.0, 50.0, 100.0],
            "bbox2D_trunc": [0.0, 0.0, 50.0, 100.0], "truncation": 0.0, "visibility": 1.0, "lidar_pts": -1,
            "segmentation_pts": 500, "depth_error": -1, "category_name": "chair"}
    cases = [
        ({}, []),
        ({"behind_camera": True, "lidar_pts": 0, "truncation": 0.9}, ["behind_camera"]),  # the loader stops there
        ({"bbox2D_trunc": [0.0, 0.0, 50.0, 30.0]}, ["min_height"]),  # 30 px <= 0.0625 * 480
        ({"bbox2D_trunc": [-1.0] * 4, "bbox2D_proj": [0.0, -300.0, 50.0, 420.0]}, ["max_height"]),  # 720 px
        ({"truncation": 0.5, "visibility": 0.2, "segmentation_pts": 0}, ["segmentation_pts==0", "truncation",
                                                                          "visibility"]),
        ({"category_name": "dontcare"}, ["ignore_name"]),
    ]
    anns = [{**base, **change} for change, _ in cases]
    many = omni3d_ignore_reasons_many(anns, [480] * len(anns))
    assert many == [omni3d_ignore_reasons(a, 480) for a in anns]
    assert [sorted(m) for m in many] == [sorted(want) for _, want in cases]
