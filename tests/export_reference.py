"""The Omni3D exporter as it stood when issue 20 began (main af69c18), kept verbatim as the reference the
columnar exporter must match byte for byte (tests/test_export_columnar.py, benchmarks/bench_export.py --reference).
Not part of the package: nothing in datagen imports it."""
# ruff: noqa

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pyarrow as pa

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
    omni3d_ignore_reasons_many,
)

SPLITS = ("train_human", "train_synthetic", "val", "test", "all")
FORMATS = ("omni3d", "parquet", "predictions", "gt")
BATCH = 50_000
MEMORY_LIMIT = "2500MB"
UNKNOWN3 = [-1.0, -1.0, -1.0]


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
    # A narrow id table first; the wide rows (and the status views) are then read in id ranges.
    con.execute("""
        CREATE OR REPLACE TEMP TABLE export_ann AS
        SELECT annotation_id, image_id, category_id,
               CAST(row_number() OVER (ORDER BY annotation_id) AS BIGINT) AS ann_int_id
        FROM annotations JOIN export_images USING (image_id) WHERE link_to IS NULL""")
    con.execute("""
        CREATE OR REPLACE TEMP TABLE export_categories AS
        SELECT category_id, CAST(row_number() OVER (ORDER BY category_id) AS BIGINT) AS int_id FROM (
          SELECT DISTINCT a.category_id FROM annotations a JOIN export_images USING (image_id))""")


IMAGES_SQL = """
SELECT e.int_id, i.image_id, i.file_path, i.width, i.height, g.K_px AS K_work, g.working_width,
       g.working_height, g.depth_artifact, g.gravity_cam,
       (SELECT min(source) FROM image_sources s WHERE s.image_id = i.image_id) AS source
FROM export_image_ids e JOIN images i USING (image_id) LEFT JOIN geometry g USING (image_id)
ORDER BY e.int_id
"""

ANNOTATIONS_SQL = """
SELECT x.annotation_id, x.ann_int_id, e.int_id AS image_int_id, i.width, i.height, c.int_id AS category_int_id,
       a.category_id, a.bbox_xyxy, a.iscrowd, a.mask_rle, a.source,
       st.ignore3D, st.reasons, st.method, st.quality, st.candidate_id, st.score_total,
       cand.generator, cand.center_cam, cand.dimensions, cand.R_cam, cand.occlusion_ratio, cand.n_points,
       g.K_px AS K_work, g.working_width, g.working_height
FROM export_ann x
JOIN annotations a USING (annotation_id)
JOIN export_image_ids e ON e.image_id = x.image_id
JOIN images i ON i.image_id = x.image_id
JOIN export_categories c ON c.category_id = x.category_id
LEFT JOIN geometry g ON g.image_id = x.image_id
LEFT JOIN (SELECT s.annotation_id, s.ignore3D, s.reasons, sel.method, sel.quality, sel.candidate_id,
                  s.score_total
           FROM annotation_status s LEFT JOIN selected sel USING (annotation_id)
           WHERE s.annotation_id BETWEEN {lo_id} AND {hi_id}) st USING (annotation_id)
LEFT JOIN final_candidates cand ON cand.candidate_id = st.candidate_id
WHERE x.ann_int_id BETWEEN {lo} AND {hi}
ORDER BY x.ann_int_id
"""


# The ingested ground truth (Omni3D sources, synth) in the same layout and id space as the export, so
# `datagen eval predictions` can score the pipeline's own boxes: `--format gt`.
GT_ANNOTATIONS_SQL = """
SELECT x.annotation_id, x.ann_int_id, e.int_id AS image_int_id, i.width, i.height, c.int_id AS category_int_id,
       a.category_id, a.bbox_xyxy, a.iscrowd, o.mask_rle, a.source,
       CASE WHEN o.gt_box3d IS NULL OR NOT o.gt_box3d.valid3D THEN 1 ELSE 0 END AS ignore3D,
       CASE WHEN o.gt_box3d IS NULL THEN ['no_ground_truth'] ELSE []::VARCHAR[] END AS reasons,
       'gt' AS method, NULL AS quality, CASE WHEN o.gt_box3d IS NOT NULL THEN 'gt' END AS candidate_id,
       CAST(NULL AS INTEGER) AS score_total, 'ground_truth' AS generator, o.gt_box3d.center_cam AS center_cam,
       o.gt_box3d.dimensions AS dimensions,
       o.gt_box3d.R_cam AS R_cam, 1.0 - coalesce(o.gt_box3d.visibility, 1.0) AS occlusion_ratio,
       p.n_points, g.K_px AS K_work, g.working_width, g.working_height
FROM export_ann x
JOIN annotations a USING (annotation_id)
JOIN export_image_ids e ON e.image_id = x.image_id
JOIN images i ON i.image_id = x.image_id
JOIN export_categories c ON c.category_id = x.category_id
LEFT JOIN objects o USING (annotation_id)
LEFT JOIN geometry g ON g.image_id = x.image_id
LEFT JOIN object_points p USING (annotation_id)
WHERE x.ann_int_id BETWEEN {lo} AND {hi}
ORDER BY x.ann_int_id
"""

# Rows per annotation query: each chunk's sort holds only its own rows.
ANN_CHUNK = 250_000


def original_K(row: dict[str, Any]) -> np.ndarray:
    """K of the original image: the geometry stage's (the dataset's, EXIF or default) scaled back to the
    original resolution; the default when the image has no geometry row."""
    return original_Ks([row.get("K_work")], [row.get("working_width")], [row["width"]], [row["height"]],
                       [row.get("working_height")])[0]


def original_Ks(K_work: list, working_width: list, width: list, height: list,
                working_height: list | None = None) -> np.ndarray:
    """Batch of :func:`original_K`: lists of length B -> (B, 3, 3). The working resolution scales each axis
    by its own factor (an SR image capped at a long edge rounds its sides separately); without
    ``working_height`` (or where it is missing) the height scales like the width."""
    w = np.asarray(width, dtype=np.float64)
    h = np.asarray(height, dtype=np.float64)
    out = default_intrinsics(1, 1)[None].repeat(len(w), 0)
    f = np.maximum(w, h)
    out[:, 0, 0], out[:, 1, 1], out[:, 0, 2], out[:, 1, 2] = f, f, (w - 1) / 2, (h - 1) / 2
    have = np.array([k is not None for k in K_work], dtype=bool)
    if have.any():
        idx = np.flatnonzero(have)
        Kw = np.asarray([K_work[i] for i in idx], dtype=np.float64)
        sx = np.asarray([working_width[i] for i in idx], dtype=np.float64) / w[have]
        sy = sx.copy()
        if working_height is not None:
            wh = np.asarray([np.nan if working_height[i] is None else working_height[i] for i in idx],
                            dtype=np.float64) / h[have]
            sy = np.where(np.isfinite(wh), wh, sx)
        out[have] = scale_intrinsics(Kw, 1.0 / sx, 1.0 / sy)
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


def _rle_area(rle: str | None, h: int, w: int) -> int:
    if not rle:
        return -1
    from pycocotools import mask as mask_utils

    return int(mask_utils.area({"size": [h, w], "counts": rle.encode()}))


def _coco_boxes(rows: list[dict[str, Any]], idx: list[int], unclipped: np.ndarray | None,
                clipped: np.ndarray | None) -> tuple[list, list]:
    """COCO ``bbox`` (XYWH px) and ``area`` (w * h px²) per row, of the box Omni3D's / WildDet3D's
    loader uses (schemas.omni3d.loader_boxes_xyxy) over the values the record holds: the truncated
    projection (rows ``idx``, -1 where unknown) else the projection, else the annotated 2D box."""
    n = len(rows)
    tight = np.array([r["bbox_xyxy"] if r["bbox_xyxy"] is not None else [np.nan] * 4 for r in rows],
                     dtype=np.float64).reshape(n, 4)
    proj = np.full((n, 4), -1.0)
    trunc = np.full((n, 4), -1.0)
    if idx:
        proj[idx], trunc[idx] = unclipped, clipped
    box = loader_boxes_xyxy(tight, proj, trunc)
    wh = box[:, 2:] - box[:, :2]
    xywh = np.nan_to_num(np.concatenate([box[:, :2], wh], axis=1), nan=-1.0)
    area = np.nan_to_num(wh[:, 0] * wh[:, 1], nan=-1.0)
    return xywh.tolist(), area.tolist()


def annotation_records(batch: pa.RecordBatch) -> Iterator[dict[str, Any]]:
    """Omni3D annotation dicts for one batch; projection, corners and K are computed for the whole batch.

    Each is also a COCO detection annotation: ``bbox`` / ``area`` of the loader box, ``iscrowd``."""
    rows = batch.to_pylist()
    has_box = [r["candidate_id"] is not None and r["center_cam"] is not None and not r["iscrowd"] for r in rows]
    idx = [i for i, h in enumerate(has_box) if h]
    proj: dict[int, tuple] = {}
    unclipped_a = clipped_a = None
    if idx:
        center = np.array([rows[i]["center_cam"] for i in idx], dtype=np.float64)
        dims = np.array([rows[i]["dimensions"] for i in idx], dtype=np.float64)
        R = np.array([rows[i]["R_cam"] for i in idx], dtype=np.float64)
        K = original_Ks([rows[i]["K_work"] for i in idx], [rows[i]["working_width"] for i in idx],
                        [rows[i]["width"] for i in idx], [rows[i]["height"] for i in idx],
                        [rows[i]["working_height"] for i in idx])
        sizes = np.array([[rows[i]["width"], rows[i]["height"]] for i in idx], dtype=np.float64)
        p = project_boxes(center, dims, R, K, sizes)
        # Lists built once per batch: numpy -> Python conversion per row is what made export slow.
        unclipped_a = np.nan_to_num(p.unclipped_xyxy, nan=-1.0)
        clipped_a = np.nan_to_num(p.clipped_xyxy, nan=-1.0)
        unclipped, clipped = unclipped_a.tolist(), clipped_a.tolist()
        corners = np.round(box_corners(center, dims, R), 6).tolist()
        behind, outside = p.behind_camera.tolist(), p.outside_fraction.tolist()
        proj = {i: (unclipped[k], clipped[k], behind[k], outside[k], corners[k]) for k, i in enumerate(idx)}
    coco_bbox, coco_area = _coco_boxes(rows, idx, unclipped_a, clipped_a)
    recs: list[tuple[dict[str, Any], bool, list[str]]] = []
    for n, r in enumerate(rows):
        reasons = list(r["reasons"] or [])
        ignore = bool(r["ignore3D"]) if r["ignore3D"] is not None else True
        if r["iscrowd"]:
            ignore, reasons = True, ["iscrowd"]
        elif r["ignore3D"] is None:
            reasons = reasons or ["not_lifted"]
        rec: dict[str, Any] = {
            "id": r["ann_int_id"], "image_id": r["image_int_id"], "category_id": r["category_int_id"],
            "category_name": r["category_id"], "bbox2D_tight": r["bbox_xyxy"],
            "segmentation_pts": _rle_area(r["mask_rle"], r["height"], r["width"]),
            "lidar_pts": int(r["n_points"]) if r["n_points"] is not None else -1, "depth_error": -1,
            "human_quality": r["quality"] if r["method"] == "human" else None,
            "source_model": r["generator"], "selection_method": r["method"],
            "score_total": int(r["score_total"]) if r["score_total"] is not None else -1,
            "datagen_id": r["annotation_id"], "source": r["source"],
        }
        if n in proj:
            unclipped, clipped, behind, outside, corners = proj[n]
            rec.update({
                "center_cam": r["center_cam"], "dimensions": r["dimensions"], "R_cam": r["R_cam"],
                "bbox3D_cam": corners, "bbox2D_proj": unclipped, "bbox2D_trunc": clipped,
                "behind_camera": behind, "truncation": outside,
                "visibility": 1.0 - r["occlusion_ratio"] if r["occlusion_ratio"] is not None else -1.0,
            })
        else:
            ignore = True
            rec.update({"center_cam": UNKNOWN3, "dimensions": UNKNOWN3, "R_cam": [UNKNOWN3] * 3,
                        "bbox3D_cam": [UNKNOWN3] * 8, "bbox2D_proj": [-1.0] * 4, "bbox2D_trunc": [-1.0] * 4,
                        "behind_camera": False, "truncation": -1.0, "visibility": -1.0})
        if not ignore:
            rec["valid3D"] = True
        recs.append((rec, ignore, reasons))
    # Omni3D's is_ignore over the batch's would-be valid records at once (per-row numpy was the cost).
    check = [n for n, (_, ignore, _) in enumerate(recs) if not ignore]
    omni = dict(zip(check, omni3d_ignore_reasons_many([recs[n][0] for n in check], [rows[n]["height"] for n in check]),
                    strict=True))
    for n, (rec, ignore, reasons) in enumerate(recs):
        if omni.get(n):
            ignore = True
            reasons = reasons + [f"omni3d:{w}" for w in omni[n]]
        r = rows[n]
        rec["valid3D"] = not ignore
        rec["ignore3D"] = int(ignore)
        rec["ignore_reasons"] = sorted(set(reasons)) if ignore else []
        # Last, so the Omni3D fields keep their bytes; COCO tools (COCOeval "bbox") read these.
        rec["bbox"], rec["area"], rec["iscrowd"] = coco_bbox[n], coco_area[n], int(bool(r["iscrowd"]))
        yield rec


class _JsonArrayWriter:
    def __init__(self, fh):
        self.fh = fh
        self.first = True

    def write(self, obj: Any) -> None:
        # orjson: the per-row JSON encoding dominated the export with the standard library.
        self.fh.write(("" if self.first else ",\n") + orjson.dumps(obj).decode())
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
        with open(tmp, "w") as fh:
            fh.write('{"info":' + json.dumps({"name": "datagen export", "split": split, "id": split,
                                              "version": "1", "source": "datagen"}) + ',\n"categories":')
            fh.write(json.dumps(categories) + ',\n"images":[\n')
            w = _JsonArrayWriter(fh)
            for batch in _batches(con, IMAGES_SQL, ticks.images):
                rows = batch.to_pylist()
                Ks = original_Ks([r["K_work"] for r in rows], [r["working_width"] for r in rows],
                                 [r["width"] for r in rows], [r["height"] for r in rows],
                                 [r["working_height"] for r in rows]).tolist()
                for r, K in zip(rows, Ks, strict=True):
                    w.write({"id": r["int_id"], "dataset_id": ids.get(r["source"], -1),
                             "dataset_name": r["source"], "file_path": _image_path(r, out_dir,
                             copy_images), "width": r["width"], "height": r["height"], "K": K,
                             "src_90_rotate": 0, "src_flagged": False, "datagen_id": r["image_id"],
                             **({"gravity_cam": r["gravity_cam"]} if r["gravity_cam"] is not None else {})})
                    report.images += 1
                    if depth and r["depth_artifact"]:
                        _write_depth(ws, r, out_dir / "depth" / split, ids.get(r["source"], -1))
                        report.depth_maps += 1
            fh.write('\n],\n"annotations":[\n')
            w = _JsonArrayWriter(fh)
            for batch in _batches(con, ann_sql, ticks.annotations):
                for rec in annotation_records(batch):
                    w.write(rec)
                    report.annotations += 1
                    report.valid += rec["valid3D"]
            fh.write("\n]}\n")
        tmp.replace(final)
        report.ignored = report.annotations - report.valid
        report.files.append(str(final))
        return report
    finally:
        ticks.stop()
        con.close()


def _image_path(r: dict, out_dir: Path, copy: bool) -> str:
    src = Path(r["file_path"])
    if not copy:
        return str(src)
    dst = out_dir / "images" / f"{r['int_id']}{src.suffix}"
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        shutil.copyfile(src, dst)
    return str(dst.relative_to(out_dir))


def _write_depth(ws: Workspace, r: dict, folder: Path, dataset_id: int) -> None:
    """The depth map at the original image's size: nearest neighbour under the pixel-centre convention
    (:func:`resize_nearest`), so a map at an integer multiple of it (a super-resolved working
    resolution) comes back exactly."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{dataset_id}_{r['int_id']}.npz"
    if path.exists():
        return
    d = np.load(ws.abspath(r["depth_artifact"]))
    if d.shape != (r["height"], r["width"]):
        d = resize_nearest(d, (r["width"], r["height"]))
    tmp = folder / f".{path.stem}.partial.npz"
    np.savez_compressed(tmp, depth=(d * 1000.0).astype(np.float32))
    tmp.replace(path)


def _export_predictions(con, out_dir: Path, split: str, report: ExportReport, ticks: _Ticks) -> ExportReport:
    path = out_dir / f"{split}_predictions.json"
    tmp = out_dir / f".{split}_predictions.partial"
    with open(tmp, "w") as fh:
        fh.write("[\n")
        w = _JsonArrayWriter(fh)
        for batch in _batches(con, ANNOTATIONS_SQL, ticks.annotations):
            for rec in annotation_records(batch):
                if rec["center_cam"] == UNKNOWN3:
                    continue
                w.write({"image_id": rec["image_id"], "category_id": rec["category_id"],
                         "category_name": rec["category_name"], "score": 1.0, "score_2d": 1.0,
                         "bbox2D_xyxy": rec["bbox2D_tight"], "center_cam": rec["center_cam"],
                         "dimensions": rec["dimensions"], "R_cam": rec["R_cam"]})
                report.annotations += 1
        fh.write("\n]\n")
    tmp.replace(path)
    report.files.append(str(path))
    return report


def _records_table(records: list[dict[str, Any]], model) -> pa.Table:
    """Export records -> Arrow table with the model's schema (schemas.omni3d), never one inferred from
    the values (an all-null column of a first batch would be typed null). Raises ExportError when the
    records' keys differ from the schema's fields or a non-null field holds nulls."""
    schema = arrow_schema(model)
    if records and set(records[0]) != set(schema.names):
        keys, names = set(records[0]), set(schema.names)
        raise ExportError(f"{model.__name__}: records have fields {sorted(keys - names)} the schema lacks and "
                          f"lack {sorted(names - keys)}")
    t = pa.Table.from_pylist(records, schema=schema)
    bad = [f.name for f, col in zip(schema, t.columns, strict=True) if not f.nullable and col.null_count]
    if bad:
        raise ExportError(f"{model.__name__}: null values in non-null fields {bad}")
    return t


def _export_parquet(ws, con, folder: Path, categories, report: ExportReport, depth: bool,
                    ids: dict[str, int], ticks: _Ticks) -> ExportReport:
    """Same content as the JSON, as Parquet files loadable with datasets.load_dataset("parquet", ...),
    written with the Arrow schemas of schemas.omni3d (Omni3DImage, Omni3DCategory, Omni3DAnnotation)."""
    import pyarrow.parquet as pq

    folder.mkdir(parents=True, exist_ok=True)
    images = []
    for batch in _batches(con, IMAGES_SQL, ticks.images):
        for r in batch.to_pylist():
            images.append({"id": r["int_id"], "dataset_id": ids.get(r["source"], -1),
                           "dataset_name": r["source"], "file_path": r["file_path"],
                           "width": r["width"], "height": r["height"], "K": original_K(r).tolist(),
                           "src_90_rotate": 0, "src_flagged": False, "datagen_id": r["image_id"],
                           "gravity_cam": r["gravity_cam"]})
            if depth and r["depth_artifact"]:
                _write_depth(ws, r, folder / "depth", ids.get(r["source"], -1))
                report.depth_maps += 1
    pq.write_table(_records_table(images, Omni3DImage), folder / "images.parquet")
    pq.write_table(_records_table(categories, Omni3DCategory), folder / "categories.parquet")
    with pq.ParquetWriter(folder / "annotations.parquet", arrow_schema(Omni3DAnnotation)) as writer:
        for batch in _batches(con, ANNOTATIONS_SQL, ticks.annotations):
            recs = list(annotation_records(batch))
            if not recs:
                continue
            writer.write_table(_records_table(recs, Omni3DAnnotation))
            report.annotations += len(recs)
            report.valid += sum(r["valid3D"] for r in recs)
    report.images = len(images)
    report.ignored = report.annotations - report.valid
    report.files += [str(folder / f) for f in ("images.parquet", "categories.parquet", "annotations.parquet")]
    return report
