"""`datagen export`: the selected boxes in the Omni3D format detectors train on (or Parquet, or predictions).

Splits: ``val`` / ``test`` come from the ``splits`` table (`datagen sample`); every other image is
train — ``train_human`` when any of its annotations has a human selection, else ``train_synthetic``
— and ``all`` is everything. An image in val/test never appears in a train split: images are keyed
by file identity, and the exporter checks the file keys of train against val/test again.

Every liftable object of an exported image is written. One whose ``annotation_status`` says
ignore3D (no surviving candidate, or rated unacceptable), or that Omni3D's own ``is_ignore`` rules
would drop, is exported with its real 2D box, ``valid3D: false``, ``ignore3D: 1`` and its reasons,
so every annotation marked valid passes Omni3D's loader. Crowd annotations are exported as ignore
regions. Unknown values are −1, never 0. Each annotation is also a COCO detection annotation (pycocotools'
COCOeval "bbox", FiftyOne, detectron2 read the file): ``bbox`` is XYWH px of the 2D box the Omni3D /
WildDet3D loader uses (truncated projection if known, else projection, else the annotated box; one
choice, schemas.omni3d.loader_boxes_xyxy), ``area`` its w * h (the box's, as those loaders set it, and
defined for box-only annotations too), ``iscrowd`` the annotation's. Ids are dense integers over the
sorted string ids, kept beside them as ``datagen_id``; categories get one id map per export.

Depth maps go beside the JSON as ``depth/{split}/{dataset_id}_{image_id}.npz`` (key ``depth``,
float32 millimetres at the original image resolution, 0 = no measurement), WildDet3D's layout. Each
image also carries our ``gravity_cam`` (the geometry stage's), so the export read back through the
``import`` depth backend (layout ``wilddet3d``) gives the same geometry.

The writer streams: rows come from DuckDB in batches and are written as they arrive, so memory
does not grow with the export.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc

from datagen.console import count_progress
from datagen.geometry.boxes import box_corners
from datagen.geometry.camera import default_intrinsics, project_boxes, resize_nearest, scale_intrinsics
from datagen.ingest.sources import dataset_ids
from datagen.store import Workspace
from schemas import arrow_schema
from schemas.omni3d import (
    Omni3DAnnotation,
    Omni3DCategory,
    Omni3DImage,
    loader_boxes_xyxy,
    omni3d_ignore_reasons_arrays,
)

SPLITS = ("train_human", "train_synthetic", "val", "test", "all")
FORMATS = ("omni3d", "parquet", "predictions", "gt")
BATCH = 50_000
MEMORY_LIMIT = "2500MB"


class ExportError(RuntimeError):
    pass


@dataclass
class ExportReport:
    split: str
    out: Path
    images: int = 0
    annotations: int = 0
    valid: int = 0
    ignored: int = 0
    depth_maps: int = 0
    files: list[str] = field(default_factory=list)


def split_images_sql(split: str) -> str:
    """SQL selecting (image_id) of one split."""
    human = "SELECT DISTINCT o.image_id FROM selections s JOIN objects o USING (annotation_id) WHERE s.method = 'human'"
    if split in ("val", "test"):
        return f"SELECT image_id FROM splits WHERE split = '{split}'"
    if split == "all":
        return "SELECT image_id FROM images"
    # human_pool images (the annotators' subset, `sample --split human_pool`) are train images.
    train = ("SELECT image_id FROM images WHERE image_id NOT IN "
             "(SELECT image_id FROM splits WHERE split IN ('val', 'test'))")
    if split == "train_human":
        return f"{train} AND image_id IN ({human})"
    if split == "train_synthetic":
        return f"{train} AND image_id NOT IN ({human})"
    raise ExportError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")


def _prepare(con, split: str) -> None:
    con.execute(f"CREATE OR REPLACE TEMP TABLE export_images AS SELECT image_id FROM ({split_images_sql(split)})")
    if split.startswith("train"):
        leak = con.execute(
            "SELECT count(*) FROM images i JOIN export_images e USING (image_id) WHERE i.file_key IN "
            "(SELECT i2.file_key FROM splits s JOIN images i2 USING (image_id) WHERE s.split IN ('val', 'test'))"
        ).fetchall()[0][0]
        if leak:
            raise ExportError(f"{leak} {split} images share a file with val/test images; refusing to export")
    con.execute("""
        CREATE OR REPLACE TEMP TABLE export_image_ids AS
        SELECT image_id, CAST(row_number() OVER (ORDER BY image_id) AS BIGINT) AS int_id FROM export_images""")
    con.execute("""
        CREATE OR REPLACE TEMP TABLE export_categories AS
        SELECT category_id, CAST(row_number() OVER (ORDER BY category_id) AS BIGINT) AS int_id FROM (
          SELECT DISTINCT a.category_id FROM annotations a JOIN export_images USING (image_id))""")
    # A narrow id table first (with the integer ids of image and category, so the wide query joins
    # neither); the wide rows (and the status views) are then read in id ranges.
    con.execute("""
        CREATE OR REPLACE TEMP TABLE export_ann AS
        SELECT x.annotation_id, x.image_id, x.category_id, x.ann_int_id, e.int_id AS image_int_id,
               c.int_id AS category_int_id
        FROM (SELECT annotation_id, image_id, category_id,
                     CAST(row_number() OVER (ORDER BY annotation_id) AS BIGINT) AS ann_int_id
              FROM annotations JOIN export_images USING (image_id) WHERE link_to IS NULL) x
        JOIN export_image_ids e USING (image_id) JOIN export_categories c USING (category_id)""")


IMAGES_SQL = """
SELECT e.int_id, i.image_id, i.file_path, i.width, i.height, g.K_px AS K_work, g.working_width,
       g.working_height, g.depth_artifact, g.gravity_cam,
       (SELECT min(source) FROM image_sources s WHERE s.image_id = i.image_id) AS source
FROM export_image_ids e JOIN images i USING (image_id) LEFT JOIN geometry g USING (image_id)
ORDER BY e.int_id
"""

# Per image, what the annotations need of it (sizes px, K of the working resolution): read once and
# gathered by image int id, not joined into each annotation row.
IMAGE_GEOMETRY_SQL = """
SELECT e.int_id, i.width, i.height, g.K_px AS K_work, g.working_width, g.working_height
FROM export_image_ids e JOIN images i USING (image_id) LEFT JOIN geometry g USING (image_id)
ORDER BY e.int_id
"""

ANNOTATIONS_SQL = """
SELECT x.annotation_id, x.ann_int_id, x.image_int_id, x.category_int_id,
       a.category_id, a.bbox_xyxy, a.iscrowd, a.mask_rle, a.source,
       st.ignore3D, st.reasons, st.selection_method AS method, st.quality, st.selected_candidate_id AS candidate_id,
       st.score_total, cand.generator, cand.center_cam, cand.dimensions, cand.R_cam, cand.occlusion_ratio, cand.n_points
FROM export_ann x
JOIN annotations a USING (annotation_id)
LEFT JOIN (SELECT * FROM annotation_status s WHERE s.annotation_id BETWEEN {lo_id} AND {hi_id}) st
  USING (annotation_id)
LEFT JOIN final_candidates cand ON cand.candidate_id = st.selected_candidate_id
WHERE x.ann_int_id BETWEEN {lo} AND {hi}
ORDER BY x.ann_int_id
"""


# The ingested ground truth (Omni3D sources, synth) in the same layout and id space as the export, so
# `datagen eval predictions` can score the pipeline's own boxes: `--format gt`.
GT_ANNOTATIONS_SQL = """
SELECT x.annotation_id, x.ann_int_id, x.image_int_id, x.category_int_id,
       a.category_id, a.bbox_xyxy, a.iscrowd, o.mask_rle, a.source,
       CASE WHEN o.gt_box3d IS NULL OR NOT o.gt_box3d.valid3D THEN 1 ELSE 0 END AS ignore3D,
       CASE WHEN o.gt_box3d IS NULL THEN ['no_ground_truth'] ELSE []::VARCHAR[] END AS reasons,
       'gt' AS method, NULL AS quality, CASE WHEN o.gt_box3d IS NOT NULL THEN 'gt' END AS candidate_id,
       CAST(NULL AS INTEGER) AS score_total, 'ground_truth' AS generator, o.gt_box3d.center_cam AS center_cam,
       o.gt_box3d.dimensions AS dimensions,
       o.gt_box3d.R_cam AS R_cam, 1.0 - coalesce(o.gt_box3d.visibility, 1.0) AS occlusion_ratio,
       p.n_points
FROM export_ann x
JOIN annotations a USING (annotation_id)
LEFT JOIN objects o USING (annotation_id)
LEFT JOIN object_points p USING (annotation_id)
WHERE x.ann_int_id BETWEEN {lo} AND {hi}
ORDER BY x.ann_int_id
"""

# Rows per annotation query: each chunk's sort holds only its own rows.
ANN_CHUNK = 250_000


def original_Ks(K_work: list, working_width: list, width: list, height: list,
                working_height: list | None = None) -> np.ndarray:
    """K (B, 3, 3) px of B original images: the geometry stage's (the dataset's, EXIF or default) scaled back
    to the original resolution; the default where an image has no geometry row (K_work None). Lists of
    length B. The working resolution scales each axis by its own factor (an SR image capped at a long edge
    rounds its sides separately); without ``working_height`` (or where it is missing) the height scales
    like the width."""
    n = len(width)
    have = np.array([k is not None for k in K_work], dtype=bool).reshape(n)
    Kw = np.full((n, 3, 3), np.nan)
    ww = np.full(n, np.nan)
    wh = np.full(n, np.nan)
    if have.any():
        idx = np.flatnonzero(have)
        Kw[idx] = np.asarray([K_work[i] for i in idx], dtype=np.float64)
        ww[idx] = np.asarray([working_width[i] for i in idx], dtype=np.float64)
        if working_height is not None:
            wh[idx] = [np.nan if working_height[i] is None else working_height[i] for i in idx]
    return _original_Ks(Kw, have, ww, np.asarray(width, dtype=np.float64), np.asarray(height, dtype=np.float64), wh)


def _original_Ks(K_work: np.ndarray, have: np.ndarray, working_width: np.ndarray, width: np.ndarray,
                 height: np.ndarray, working_height: np.ndarray) -> np.ndarray:
    """:func:`original_Ks` over arrays: K_work (B, 3, 3) px of the working resolution, used where ``have``
    (B,) bool; working_width, working_height (B,) px (NaN height: scale it like the width); width,
    height (B,) px of the original images."""
    w, h = width, height
    out = default_intrinsics(1, 1)[None].repeat(len(w), 0)
    f = np.maximum(w, h)
    out[:, 0, 0], out[:, 1, 1], out[:, 0, 2], out[:, 1, 2] = f, f, (w - 1) / 2, (h - 1) / 2
    if have.any():
        sx = working_width[have] / w[have]
        wh = working_height[have] / h[have]
        sy = np.where(np.isfinite(wh), wh, sx)
        out[have] = scale_intrinsics(K_work[have], 1.0 / sx, 1.0 / sy)
    return out


def _batches(con, sql: str, tick: Callable[[int], None] | None = None) -> Iterator[pa.RecordBatch]:
    """The query's rows in record batches; ``tick(n)`` once each batch of n rows has been handled."""
    for batch in _query_batches(con, sql):
        yield batch
        if tick is not None:
            tick(batch.num_rows)


def _query_batches(con, sql: str) -> Iterator[pa.RecordBatch]:
    if "{lo}" not in sql:
        yield from con.sql(sql).to_arrow_reader(BATCH)
        return
    (n,) = con.execute("SELECT count(*) FROM export_ann").fetchall()[0]
    for lo in range(1, n + 1, ANN_CHUNK):
        hi = min(lo + ANN_CHUNK - 1, n)
        # ann_int_id follows the sorted annotation ids, so a chunk is also an id range: that filter
        # reaches the scans inside the status views (grouped by annotation_id).
        lo_id, hi_id = (con.execute("SELECT annotation_id FROM export_ann WHERE ann_int_id = ?", [k]).fetchall()[0][0]
                        for k in (lo, hi))
        q = sql.format(lo=lo, hi=hi, lo_id=_sql_literal(lo_id), hi_id=_sql_literal(hi_id))
        yield from con.sql(q).to_arrow_reader(BATCH)


def _sql_literal(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


# ------------------------------------------------------------------------------------ columns of a batch
# The export works on columns: a batch's values are numpy arrays / Python lists per field, computed at
# once, and each field's JSON text comes from one orjson call over the whole column (so the bytes are
# orjson's, as when it encoded one dict per record). Per-row Python dicts were the export's cost.


def _array(col: pa.Array, shape: tuple[int, ...]) -> np.ndarray:
    """A (nested) list column of numbers -> float64 (N, *shape), NaN where a row (or a value) is null."""
    n = len(col)
    out = np.full((n, *shape), np.nan)
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    if valid.any():
        vals = col.filter(pa.array(valid)) if not valid.all() else col
        for _ in shape:
            vals = vals.flatten()
        out[valid] = vals.to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, *shape)
    return out


def _ints(col: pa.Array, missing: int) -> np.ndarray:
    """An integer (or bool) column -> int64 (N,), ``missing`` where null (int() of a float value)."""
    return np.asarray(pc.fill_null(col, missing).to_numpy(zero_copy_only=False)).astype(np.int64)


def _floats(col: pa.Array) -> np.ndarray:
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)


@dataclass
class _ImageColumns:
    """One batch of exported images: (B,) arrays / lists; K (B, 3, 3) px of the original image."""

    int_id: np.ndarray
    datagen_id: list
    source: list
    dataset_id: np.ndarray
    file_path: list
    width: np.ndarray
    height: np.ndarray
    K: np.ndarray
    gravity: np.ndarray
    has_gravity: np.ndarray
    depth_artifact: list


def _image_columns(batch: pa.RecordBatch, ids: dict[str, int]) -> _ImageColumns:
    c = batch.column
    source = c("source").to_pylist()
    K = _original_Ks(_array(c("K_work"), (3, 3)), c("K_work").is_valid().to_numpy(zero_copy_only=False),
                     _floats(c("working_width")), _floats(c("width")), _floats(c("height")),
                     _floats(c("working_height")))
    return _ImageColumns(
        int_id=_ints(c("int_id"), -1), datagen_id=c("image_id").to_pylist(), source=source,
        dataset_id=np.array([ids.get(s, -1) for s in source], dtype=np.int64).reshape(-1),
        file_path=c("file_path").to_pylist(), width=_ints(c("width"), -1), height=_ints(c("height"), -1), K=K,
        gravity=_array(c("gravity_cam"), (3,)), has_gravity=c("gravity_cam").is_valid().to_numpy(zero_copy_only=False),
        depth_artifact=c("depth_artifact").to_pylist())


@dataclass
class _ImageGeometry:
    """Every exported image's sizes (M,) px and K (M, 3, 3) px of the original image, row = int id - 1."""

    width: np.ndarray
    height: np.ndarray
    K: np.ndarray


def _image_geometry(con) -> _ImageGeometry:
    t = con.sql(IMAGE_GEOMETRY_SQL).arrow()
    if hasattr(t, "read_all"):
        t = t.read_all()
    t = t.combine_chunks()
    int_id = _ints(t.column("int_id").combine_chunks(), -1) if t.num_rows else np.zeros(0, dtype=np.int64)
    if not np.array_equal(int_id, np.arange(1, len(int_id) + 1)):
        raise ExportError("an exported image has several geometry rows (table `geometry`); rerun the geometry stage")
    c = {k: t.column(k).combine_chunks() for k in t.column_names}
    width, height = _floats(c["width"]), _floats(c["height"])
    K = _original_Ks(_array(c["K_work"], (3, 3)), c["K_work"].is_valid().to_numpy(zero_copy_only=False),
                     _floats(c["working_width"]), width, height, _floats(c["working_height"]))
    return _ImageGeometry(width, height, K)


@dataclass
class _AnnotationColumns:
    """One batch of exported annotations, field by field (the keys of schemas.omni3d.Omni3DAnnotation):
    (N,) arrays / lists; boxes (N, 4) XYXY px of the original image (tight: NaN rows where the annotation
    has none); center_cam, dimensions (N, 3) m; R_cam (N, 3, 3); bbox3D_cam (N, 8, 3) m; -1 = unknown."""

    id: np.ndarray
    image_id: np.ndarray
    category_id: np.ndarray
    category_name: list
    bbox2D_tight: np.ndarray
    tight_missing: np.ndarray
    segmentation_pts: np.ndarray
    lidar_pts: np.ndarray
    human_quality: list
    source_model: list
    selection_method: list
    score_total: np.ndarray
    datagen_id: list
    source: list
    center_cam: np.ndarray
    dimensions: np.ndarray
    R_cam: np.ndarray
    bbox3D_cam: np.ndarray
    bbox2D_proj: np.ndarray
    bbox2D_trunc: np.ndarray
    behind_camera: np.ndarray
    truncation: np.ndarray
    visibility: np.ndarray
    valid3D: np.ndarray
    ignore_reasons: list
    bbox: np.ndarray
    area: np.ndarray
    iscrowd: np.ndarray
    has_box: np.ndarray

    @property
    def n(self) -> int:
        return len(self.id)


def _rle_areas(rles: list, heights: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Mask areas px (N,) of COCO RLE strings, -1 where there is no mask."""
    out = np.full(len(rles), -1, dtype=np.int64)
    idx = [i for i, r in enumerate(rles) if r]
    if idx:
        from pycocotools import mask as mask_utils

        out[idx] = mask_utils.area([{"size": [int(heights[i]), int(widths[i])], "counts": rles[i].encode()}
                                    for i in idx])
    return out


def annotation_columns(batch: pa.RecordBatch, images: _ImageGeometry) -> _AnnotationColumns:
    """The exported fields of one batch of ANNOTATIONS_SQL / GT_ANNOTATIONS_SQL rows, computed per column.

    An annotation has a 3D box when it has a selected candidate with a centre and is not a crowd; the rest
    get -1 boxes and ignore3D. The would-be valid ones then pass Omni3D's ``is_ignore`` rules (all at once)
    and each is also a COCO detection annotation: ``bbox`` / ``area`` of the loader box, ``iscrowd``."""
    c = batch.column
    n = batch.num_rows
    image_row = _ints(c("image_int_id"), -1) - 1
    width, height = images.width[image_row], images.height[image_row]
    iscrowd = pc.fill_null(c("iscrowd"), False).to_numpy(zero_copy_only=False).astype(bool)
    has_box = (c("candidate_id").is_valid().to_numpy(zero_copy_only=False)
               & c("center_cam").is_valid().to_numpy(zero_copy_only=False) & ~iscrowd)
    idx = np.flatnonzero(has_box)
    center = np.full((n, 3), -1.0)
    dims = np.full((n, 3), -1.0)
    R = np.full((n, 3, 3), -1.0)
    corners = np.full((n, 8, 3), -1.0)
    proj = np.full((n, 4), -1.0)
    trunc = np.full((n, 4), -1.0)
    behind = np.zeros(n, dtype=bool)
    outside = np.full(n, -1.0)
    visibility = np.full(n, -1.0)
    if len(idx):
        sel = pa.array(has_box)
        center[idx] = _array(c("center_cam").filter(sel), (3,))
        dims[idx] = _array(c("dimensions").filter(sel), (3,))
        R[idx] = _array(c("R_cam").filter(sel), (3, 3))
        K = images.K[image_row[idx]]
        p = project_boxes(center[idx], dims[idx], R[idx], K, np.stack([width[idx], height[idx]], axis=1))
        proj[idx] = np.nan_to_num(p.unclipped_xyxy, nan=-1.0)
        trunc[idx] = np.nan_to_num(p.clipped_xyxy, nan=-1.0)
        corners[idx] = np.round(box_corners(center[idx], dims[idx], R[idx]), 6)
        behind[idx], outside[idx] = p.behind_camera, p.outside_fraction
        occ_col = c("occlusion_ratio").filter(sel)
        visibility[idx] = np.where(occ_col.is_valid().to_numpy(zero_copy_only=False), 1.0 - _floats(occ_col), -1.0)
    tight = _array(c("bbox_xyxy"), (4,))
    tight_missing = ~c("bbox_xyxy").is_valid().to_numpy(zero_copy_only=False)
    # COCO bbox / area: the loader's box over the values the record holds.
    box = loader_boxes_xyxy(tight, proj, trunc)
    wh = box[:, 2:] - box[:, :2]
    coco_bbox = np.nan_to_num(np.concatenate([box[:, :2], wh], axis=1), nan=-1.0)
    coco_area = np.nan_to_num(wh[:, 0] * wh[:, 1], nan=-1.0)

    status = c("ignore3D")
    status_missing = ~status.is_valid().to_numpy(zero_copy_only=False)
    ignore = np.where(status_missing, True, _ints(status, 1) != 0) | iscrowd | ~has_box
    seg = _rle_areas(c("mask_rle").to_pylist(), height, width)
    lidar = _ints(c("n_points"), -1)
    category_name = c("category_id").to_pylist()
    check = np.flatnonzero(~ignore)
    omni = omni3d_ignore_reasons_arrays(
        behind[check], np.ones(len(check), dtype=bool), dims[check], lidar[check], seg[check],
        np.full(len(check), -1.0), tight[check], proj[check], trunc[check], center[check, 2], height[check],
        outside[check], visibility[check], [category_name[i] for i in check])
    reasons: list[list[str]] = [[] for _ in range(n)]
    for i, why in zip(check.tolist(), omni, strict=True):
        if why:
            ignore[i] = True
            reasons[i] = [f"omni3d:{w}" for w in why]
    ignored = np.flatnonzero(ignore)
    stated = c("reasons").take(pa.array(ignored)).to_pylist()
    merged: dict[tuple, list[str]] = {}  # few distinct combinations: sort each once
    for i, given in zip(ignored.tolist(), stated, strict=True):
        if iscrowd[i]:
            given = ["iscrowd"]
        elif status_missing[i]:
            given = given or ["not_lifted"]
        key = (*(given or ()), *reasons[i])
        if key not in merged:
            merged[key] = sorted(set(key))
        reasons[i] = merged[key]
    method = c("method").to_pylist()
    return _AnnotationColumns(
        id=_ints(c("ann_int_id"), -1), image_id=_ints(c("image_int_id"), -1),
        category_id=_ints(c("category_int_id"), -1), category_name=category_name, bbox2D_tight=tight,
        tight_missing=tight_missing, segmentation_pts=seg, lidar_pts=lidar,
        human_quality=[q if m == "human" else None for q, m in zip(c("quality").to_pylist(), method, strict=True)],
        source_model=c("generator").to_pylist(), selection_method=method, score_total=_ints(c("score_total"), -1),
        datagen_id=c("annotation_id").to_pylist(),
        source=c("source").to_pylist(), center_cam=center, dimensions=dims, R_cam=R, bbox3D_cam=corners,
        bbox2D_proj=proj, bbox2D_trunc=trunc, behind_camera=behind, truncation=outside, visibility=visibility,
        valid3D=~ignore, ignore_reasons=reasons, bbox=coco_bbox, area=coco_area, iscrowd=iscrowd.astype(np.int64),
        has_box=has_box)


# ------------------------------------------------------------------------------------------- JSON text


# A column's JSON texts: (opening, N bodies, closing) - the pieces every row shares stay out of the
# per-row strings (Arrow joins them); or one bytes value for every row; or a list of N texts, None
# where the row leaves the key out.
Texts = tuple[bytes, list[bytes], bytes]


def _json_numbers(a: np.ndarray) -> Texts:
    """orjson's text of each row of a numeric or bool (N,), (N, k) or (N, k, m) array (NaN -> null)."""
    depth = a.ndim - 1
    open_, close = b"[" * depth, b"]" * depth
    if len(a) == 0:
        return open_, [], close
    # One orjson call over the array (its float text is the same as for Python floats), split per row:
    # numbers hold no brackets or commas.
    text = orjson.dumps(np.ascontiguousarray(a), option=orjson.OPT_SERIALIZE_NUMPY)
    if depth == 0:
        return b"", text[1:-1].split(b","), b""
    return open_, text[1 + depth:-1 - depth].split(close + b"," + open_), close


def _json_strings(values: list) -> Texts | bytes:
    """orjson's text of each value of a list of str (None -> null)."""
    present = [v for v in values if v is not None]
    if not present:
        return b"null"
    # Inside an encoded string every quote is escaped, so '","' only ever separates two elements.
    bodies = orjson.dumps(present)[2:-2].split(b'","')
    if len(present) == len(values):
        return b'"', bodies, b'"'
    it = iter(bodies)
    return b"", [b"null" if v is None else b'"' + next(it) + b'"' for v in values], b""


def _json_reasons(cols: _AnnotationColumns) -> Texts:
    """``ignore_reasons``: [] for the valid rows, one orjson call per ignored row."""
    texts = [b"[]"] * cols.n
    done: dict[int, bytes] = {}  # rows share their reason lists (annotation_columns)
    for i in np.flatnonzero(~cols.valid3D).tolist():
        r = cols.ignore_reasons[i]
        t = done.get(id(r))
        if t is None:
            t = done[id(r)] = orjson.dumps(r)
        texts[i] = t
    return b"", texts, b""


def _json_rows(fields: list[tuple[str, Any]], n: int) -> pa.Array:
    """One JSON object per row (N,), keys in the given order: (key, texts) pairs (``Texts``, one bytes
    value for every row, or a list of N bytes with None where the row leaves the key out)."""
    parts: list[Any] = []
    literal = b"{"
    for i, (key, texts) in enumerate(fields):
        sep = (b"" if i == 0 else b",") + orjson.dumps(key) + b":"
        if isinstance(texts, bytes):
            literal += sep + texts
        elif isinstance(texts, list):  # an optional key: its separator travels with its value
            parts += [pa.scalar(literal, pa.binary()),
                      pa.array([b"" if t is None else sep + t for t in texts], pa.binary())]
            literal = b""
        else:
            open_, bodies, close = texts
            parts += [pa.scalar(literal + sep + open_, pa.binary()), pa.array(bodies, pa.binary())]
            literal = close
    parts.append(pa.scalar(literal + b"}", pa.binary()))
    if not any(isinstance(p, pa.Array) for p in parts):
        parts.insert(0, pa.array([b""] * n, pa.binary()))
    return pc.binary_join_element_wise(*parts, pa.scalar(b"", pa.binary()))


def _tight_texts(cols: _AnnotationColumns) -> Texts:
    """``bbox2D_tight``: null where the annotation has no box."""
    open_, bodies, close = _json_numbers(np.where(cols.tight_missing[:, None], 0.0, cols.bbox2D_tight))
    if not cols.tight_missing.any():
        return open_, bodies, close
    texts = [open_ + b + close for b in bodies]
    for i in np.flatnonzero(cols.tight_missing).tolist():
        texts[i] = b"null"
    return b"", texts, b""


def annotation_json(cols: _AnnotationColumns) -> pa.Array:
    """The Omni3D annotation objects of one batch as JSON text (N,) (keys in Omni3DAnnotation's order)."""
    ignored = ~cols.valid3D
    return _json_rows([
        ("id", _json_numbers(cols.id)), ("image_id", _json_numbers(cols.image_id)),
        ("category_id", _json_numbers(cols.category_id)), ("category_name", _json_strings(cols.category_name)),
        ("bbox2D_tight", _tight_texts(cols)), ("segmentation_pts", _json_numbers(cols.segmentation_pts)),
        ("lidar_pts", _json_numbers(cols.lidar_pts)), ("depth_error", b"-1"),
        ("human_quality", _json_strings(cols.human_quality)), ("source_model", _json_strings(cols.source_model)),
        ("selection_method", _json_strings(cols.selection_method)), ("score_total", _json_numbers(cols.score_total)),
        ("datagen_id", _json_strings(cols.datagen_id)), ("source", _json_strings(cols.source)),
        ("center_cam", _json_numbers(cols.center_cam)), ("dimensions", _json_numbers(cols.dimensions)),
        ("R_cam", _json_numbers(cols.R_cam)), ("bbox3D_cam", _json_numbers(cols.bbox3D_cam)),
        ("bbox2D_proj", _json_numbers(cols.bbox2D_proj)), ("bbox2D_trunc", _json_numbers(cols.bbox2D_trunc)),
        ("behind_camera", _json_numbers(cols.behind_camera)), ("truncation", _json_numbers(cols.truncation)),
        ("visibility", _json_numbers(cols.visibility)), ("valid3D", _json_numbers(cols.valid3D)),
        ("ignore3D", _json_numbers(ignored.astype(np.int64))),
        ("ignore_reasons", _json_reasons(cols)),
        # Last, so the Omni3D fields keep their bytes; COCO tools (COCOeval "bbox") read these.
        ("bbox", _json_numbers(cols.bbox)), ("area", _json_numbers(cols.area)),
        ("iscrowd", _json_numbers(cols.iscrowd)),
    ], cols.n)


def _prediction_json(cols: _AnnotationColumns) -> pa.Array:
    """The rows with a 3D box as `datagen eval predictions` records (score 1), JSON text."""
    keep = cols.has_box & ~np.all(cols.center_cam == -1.0, axis=1)
    idx = np.flatnonzero(keep)
    sub = {k: [getattr(cols, k)[i] for i in idx] if isinstance(getattr(cols, k), list) else getattr(cols, k)[idx]
           for k in ("image_id", "category_id", "category_name", "center_cam", "dimensions", "R_cam")}
    open_, tight, close = _tight_texts(cols)
    return _json_rows([
        ("image_id", _json_numbers(sub["image_id"])), ("category_id", _json_numbers(sub["category_id"])),
        ("category_name", _json_strings(sub["category_name"])), ("score", b"1.0"), ("score_2d", b"1.0"),
        ("bbox2D_xyxy", (open_, [tight[i] for i in idx], close)), ("center_cam", _json_numbers(sub["center_cam"])),
        ("dimensions", _json_numbers(sub["dimensions"])), ("R_cam", _json_numbers(sub["R_cam"])),
    ], len(idx))


def image_json(cols: _ImageColumns, file_paths: list[str]) -> pa.Array:
    """The Omni3D image objects of one batch as JSON text (keys in Omni3DImage's order; ``gravity_cam``
    only where the image has one)."""
    open_, gravity, close = _json_numbers(cols.gravity)
    return _json_rows([
        ("id", _json_numbers(cols.int_id)), ("dataset_id", _json_numbers(cols.dataset_id)),
        ("dataset_name", _json_strings(cols.source)), ("file_path", _json_strings(file_paths)),
        ("width", _json_numbers(cols.width)), ("height", _json_numbers(cols.height)), ("K", _json_numbers(cols.K)),
        ("src_90_rotate", b"0"), ("src_flagged", b"false"), ("datagen_id", _json_strings(cols.datagen_id)),
        ("gravity_cam", [open_ + g + close if has else None
                         for g, has in zip(gravity, cols.has_gravity.tolist(), strict=True)]),
    ], len(cols.int_id))


class _JsonArrayWriter:
    """Writes batches of JSON texts as the elements of one array, ",\\n" between them."""

    def __init__(self, fh):
        self.fh = fh
        self.first = True

    def write(self, texts: pa.Array) -> None:
        if len(texts) == 0:
            return
        lists = pa.ListArray.from_arrays(pa.array([0, len(texts)], pa.int32()), texts)
        joined = pc.binary_join(lists, pa.scalar(b",\n", pa.binary()))[0].as_buffer()
        if not self.first:
            self.fh.write(b",\n")
        self.fh.write(joined)
        self.first = False


class _Ticks:
    """The export's progress bars: images and annotations handled, out of the split's counts."""

    def __init__(self, progress: bool):
        self.bar = count_progress(progress)
        self.images: Callable[[int], None] | None = None
        self.annotations: Callable[[int], None] | None = None

    def start(self, con, split: str, fmt: str) -> None:
        n_img = con.execute("SELECT count(*) FROM export_image_ids").fetchall()[0][0]
        n_ann = con.execute("SELECT count(*) FROM export_ann").fetchall()[0][0]
        self.bar.start()
        tasks = {}
        for what, n in (("images", n_img), ("annotations", n_ann)):
            if what == "images" and fmt == "predictions":
                continue
            tasks[what] = self.bar.add_task(f"export {split} ({fmt}): {what}", total=n, unit=what)
        self.images = (lambda k: self.bar.advance(tasks["images"], k)) if "images" in tasks else None
        self.annotations = lambda k: self.bar.advance(tasks["annotations"], k)

    def stop(self) -> None:
        self.bar.stop()


def export_split(ws: Workspace, split: str, out_dir: Path, fmt: str = "omni3d", copy_images: bool = False,
                 depth: bool = True, progress: bool = False) -> ExportReport:
    """Write one split. fmt: omni3d (JSON) | parquet | predictions | gt (the ingested ground truth, same ids).

    Reads the tables as they are: callers that must not export a missing or stale selection bring the
    stages up to date first (``datagen.prerequisites.ensure_stages``, as ``datagen export`` does).
    ``progress`` shows bars of images and annotations written (on stderr)."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}: {' | '.join(FORMATS)}")
    ann_sql = GT_ANNOTATIONS_SQL if fmt == "gt" else ANNOTATIONS_SQL
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = ExportReport(split, out_dir)
    ids = dataset_ids(ws)  # Omni3D's integer dataset_id per source, fixed at ingest (table `sources`)
    ticks = _Ticks(progress)
    con = ws.connect()
    try:
        # Bounded memory: the joins and sorts over millions of rows spill to the workspace's tmp folder.
        con.execute(f"SET memory_limit = '{MEMORY_LIMIT}'")
        con.execute(f"SET temp_directory = '{ws.tmp_dir / 'duckdb'}'")
        con.execute("SET preserve_insertion_order = false")  # every query that needs an order says ORDER BY
        _prepare(con, split)
        ticks.start(con, split, fmt)
        # val/test: categories with too few sampled images are flagged, and the evaluator skips them.
        categories = [{"id": int(i), "name": c, "rare_category": bool(rare)} for c, i, rare in con.execute(
            "SELECT e.category_id, e.int_id, coalesce(s.rare_category, false) FROM export_categories e "
            "LEFT JOIN split_categories s ON s.category_id = e.category_id AND s.split = ? ORDER BY e.int_id",
            [split]).fetchall()]
        if fmt == "predictions":
            return _export_predictions(con, out_dir, split, report, ticks)
        tmp = out_dir / f".{split}.{fmt}.partial"
        final = out_dir / {"omni3d": f"{split}.json", "gt": f"{split}_gt.json"}.get(fmt, split)
        if fmt == "parquet":
            return _export_parquet(ws, con, final, categories, report, depth, ids, ticks)
        with open(tmp, "wb") as fh:
            fh.write(('{"info":' + json.dumps({"name": "datagen export", "split": split, "id": split,
                                               "version": "1", "source": "datagen"}) + ',\n"categories":'
                      + json.dumps(categories) + ',\n"images":[\n').encode())
            w = _JsonArrayWriter(fh)
            for batch in _batches(con, IMAGES_SQL, ticks.images):
                cols = _image_columns(batch, ids)
                w.write(image_json(cols, _image_paths(cols, out_dir, copy_images)))
                report.images += len(cols.int_id)
                if depth:
                    report.depth_maps += _write_depths(ws, cols, out_dir / "depth" / split)
            fh.write(b'\n],\n"annotations":[\n')
            w = _JsonArrayWriter(fh)
            images = _image_geometry(con)
            for batch in _batches(con, ann_sql, ticks.annotations):
                cols = annotation_columns(batch, images)
                w.write(annotation_json(cols))
                report.annotations += cols.n
                report.valid += int(cols.valid3D.sum())
            fh.write(b"\n]}\n")
        tmp.replace(final)
        report.ignored = report.annotations - report.valid
        report.files.append(str(final))
        return report
    finally:
        ticks.stop()
        con.close()


# A path str(Path(p)) would rewrite: repeated or trailing slashes, "." components, or empty.
_NOT_NORMAL = re.compile(r"//|(?:^|/)\.(?:/|$)|./$")


def _image_paths(cols: _ImageColumns, out_dir: Path, copy: bool) -> list[str]:
    """``file_path`` of each image as written: the source path as pathlib spells it, or (``copy``) the
    copied file's path relative to the export folder."""
    if copy:
        return [_copy_image(src, int(i), out_dir) for src, i in zip(cols.file_path, cols.int_id.tolist(), strict=True)]
    return [str(Path(p)) if not p or _NOT_NORMAL.search(p) else p for p in cols.file_path]


def _copy_image(file_path: str, int_id: int, out_dir: Path) -> str:
    src = Path(file_path)
    dst = out_dir / "images" / f"{int_id}{src.suffix}"
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        shutil.copyfile(src, dst)
    return str(dst.relative_to(out_dir))


def _write_depths(ws: Workspace, cols: _ImageColumns, folder: Path) -> int:
    """Write the depth maps of a batch's images that have one; returns how many."""
    n = 0
    for k, artifact in enumerate(cols.depth_artifact):
        if artifact:
            _write_depth(ws, artifact, int(cols.int_id[k]), int(cols.width[k]), int(cols.height[k]), folder,
                         int(cols.dataset_id[k]))
            n += 1
    return n


def _write_depth(ws: Workspace, artifact: str, int_id: int, width: int, height: int, folder: Path,
                 dataset_id: int) -> None:
    """The depth map at the original image's size: nearest neighbour under the pixel-centre convention
    (:func:`resize_nearest`), so a map at an integer multiple of it (a super-resolved working
    resolution) comes back exactly."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{dataset_id}_{int_id}.npz"
    if path.exists():
        return
    d = np.load(ws.abspath(artifact))
    if d.shape != (height, width):
        d = resize_nearest(d, (width, height))
    tmp = folder / f".{path.stem}.partial.npz"
    np.savez_compressed(tmp, depth=(d * 1000.0).astype(np.float32))
    tmp.replace(path)


def _export_predictions(con, out_dir: Path, split: str, report: ExportReport, ticks: _Ticks) -> ExportReport:
    path = out_dir / f"{split}_predictions.json"
    tmp = out_dir / f".{split}_predictions.partial"
    with open(tmp, "wb") as fh:
        fh.write(b"[\n")
        w = _JsonArrayWriter(fh)
        images = _image_geometry(con)
        for batch in _batches(con, ANNOTATIONS_SQL, ticks.annotations):
            texts = _prediction_json(annotation_columns(batch, images))
            w.write(texts)
            report.annotations += len(texts)
        fh.write(b"\n]\n")
    tmp.replace(path)
    report.files.append(str(path))
    return report


def _checked_table(columns: dict[str, Any], model) -> pa.Table:
    """Columns -> Arrow table with the model's schema (schemas.omni3d), never one inferred from the values
    (an all-null column of a first batch would be typed null). Raises ExportError when the columns differ
    from the schema's fields or a non-null field holds nulls."""
    schema = arrow_schema(model)
    if set(columns) != set(schema.names):
        keys, names = set(columns), set(schema.names)
        raise ExportError(f"{model.__name__}: records have fields {sorted(keys - names)} the schema lacks and "
                          f"lack {sorted(names - keys)}")
    arrays = []
    for f in schema:
        v = columns[f.name]
        arrays.append(pa.array(v.tolist() if isinstance(v, np.ndarray) else v, type=f.type))
    t = pa.Table.from_arrays(arrays, schema=schema)
    bad = [f.name for f, col in zip(schema, t.columns, strict=True) if not f.nullable and col.null_count]
    if bad:
        raise ExportError(f"{model.__name__}: null values in non-null fields {bad}")
    return t


def _annotation_table(cols: _AnnotationColumns) -> pa.Table:
    tight: list = cols.bbox2D_tight.tolist()
    for i in np.flatnonzero(cols.tight_missing).tolist():
        tight[i] = None
    names = arrow_schema(Omni3DAnnotation).names
    values = {k: getattr(cols, k) for k in names if k not in ("bbox2D_tight", "depth_error", "ignore3D")}
    return _checked_table({**values, "bbox2D_tight": tight, "depth_error": np.full(cols.n, -1.0),
                           "ignore3D": (~cols.valid3D).astype(np.int64)}, Omni3DAnnotation)


def _export_parquet(ws, con, folder: Path, categories, report: ExportReport, depth: bool,
                    ids: dict[str, int], ticks: _Ticks) -> ExportReport:
    """Same content as the JSON, as Parquet files loadable with datasets.load_dataset("parquet", ...),
    written with the Arrow schemas of schemas.omni3d (Omni3DImage, Omni3DCategory, Omni3DAnnotation)."""
    import pyarrow.parquet as pq

    folder.mkdir(parents=True, exist_ok=True)
    with pq.ParquetWriter(folder / "images.parquet", arrow_schema(Omni3DImage)) as writer:
        for batch in _batches(con, IMAGES_SQL, ticks.images):
            cols = _image_columns(batch, ids)
            gravity: list = cols.gravity.tolist()
            for i in np.flatnonzero(~cols.has_gravity).tolist():
                gravity[i] = None
            writer.write_table(_checked_table({
                "id": cols.int_id, "dataset_id": cols.dataset_id, "dataset_name": cols.source,
                "file_path": cols.file_path, "width": cols.width, "height": cols.height, "K": cols.K,
                "src_90_rotate": np.zeros(len(cols.int_id), dtype=np.int64),
                "src_flagged": np.zeros(len(cols.int_id), dtype=bool), "datagen_id": cols.datagen_id,
                "gravity_cam": gravity}, Omni3DImage))
            report.images += len(cols.int_id)
            if depth:
                report.depth_maps += _write_depths(ws, cols, folder / "depth")
    pq.write_table(_checked_table({k: [c[k] for c in categories] for k in ("id", "name", "rare_category")},
                                  Omni3DCategory), folder / "categories.parquet")
    images = _image_geometry(con)
    with pq.ParquetWriter(folder / "annotations.parquet", arrow_schema(Omni3DAnnotation)) as writer:
        for batch in _batches(con, ANNOTATIONS_SQL, ticks.annotations):
            cols = annotation_columns(batch, images)
            if not cols.n:
                continue
            writer.write_table(_annotation_table(cols))
            report.annotations += cols.n
            report.valid += int(cols.valid3D.sum())
    report.ignored = report.annotations - report.valid
    report.files += [str(folder / f) for f in ("images.parquet", "categories.parquet", "annotations.parquet")]
    return report
