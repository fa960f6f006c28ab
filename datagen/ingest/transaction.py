"""The ingest transaction: rows are staged as Parquet under ``ws/tmp/ingest-<batch>/`` while the
annotation file is read, and committed at the end in one vectorised DuckDB pass.

Commit protocol:
1. resolve staged images against the workspace by file identity (reuse the image_id of an existing
   file), assign new shards, drop duplicate files, link annotations to the same object of earlier
   sources (IoU in SQL), dedupe against what is already there;
2. write each table's final part(s) into the staging folder, sorted by shard (DuckDB sorts);
3. rename them into ``tables/<table>/ingest-<batch>-<n>.parquet`` (errors, and the ``sources`` row of a
   source new to the workspace: ``ingest-<batch>.parquet``);
4. write the IngestBatchRow last: it is the commit marker.
A crash before step 4 leaves parts of a batch with no IngestBatchRow; the next ingest removes them
(``recover``) before it starts. An ingest holds the workspace lock (:mod:`datagen.lock`, waiting
for it when another ingest or a run holds it), so ingests of one workspace are serialised and never
overlap a run.
"""

from __future__ import annotations

import datetime as dt
import math
import re
import shutil
import uuid
from collections.abc import Iterable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datagen import partsums
from datagen.config import Config
from datagen.ingest.sources import assign_dataset_id
from datagen.lock import workspace_lock
from datagen.store import TABLES, Workspace
from schemas import (
    AnnotationRow,
    CategorySourceRow,
    ErrorRow,
    GTBox3D,
    ImageRow,
    ImageSourceRow,
    IngestBatchRow,
    SourceRow,
    arrow_schema,
    rows_to_table,
)

STAGE = "ingest"
PART_RE = re.compile(r"^ingest-(\d{8}T\d{6}Z_[0-9a-f]{8})(?:-\d+)?\.parquet$")
ANNOTATION_ROW_GROUP = 16_384
LINK_ROUNDS = 8
LINK_ALL_PAIRS_MAX = 4096  # a group of an image and category with more new x existing pairs uses the grid

_F64 = pa.float64()
_VEC4 = arrow_schema(AnnotationRow).field("bbox_xyxy").type
_MAT3 = arrow_schema(ImageSourceRow).field("K_px").type
_VEC3 = arrow_schema(ImageSourceRow).field("gravity_cam").type
GT_BOX_TYPE = pa.struct(list(arrow_schema(GTBox3D)))

STAGED_IMAGES = pa.schema(
    [
        ("idx", pa.int64()),
        ("source_image_id", pa.string()),
        ("file_name", pa.string()),
        ("file_path", pa.string()),
        ("width", pa.int64()),
        ("height", pa.int64()),
        ("file_key", pa.string()),
        ("exif_focal_px", _F64),
        ("K_px", _MAT3),
        ("gravity_cam", _VEC3),
        ("depth_path", pa.string()),
        ("depth_scale", _F64),
        ("scene", pa.string()),
        ("not_exhaustive_category_ids", pa.list_(pa.string())),
        ("neg_category_ids", pa.list_(pa.string())),
    ]
)
STAGED_ANNOTATIONS = pa.schema(
    [
        ("idx", pa.int64()),
        ("annotation_id", pa.string()),
        ("source_annotation_id", pa.string()),
        ("source_image_id", pa.string()),
        ("category_id", pa.string()),
        ("bbox_xyxy", _VEC4),
        ("area", _F64),
        ("iscrowd", pa.bool_()),
        ("mask_rle", pa.string()),
        ("gt_box3d", GT_BOX_TYPE),
    ]
)
STAGED_ERRORS = pa.schema([("key", pa.string()), ("kind", pa.string()), ("message", pa.string())])


def new_batch_id() -> str:
    """Sortable by time and unique: ``20250101T120000Z_1a2b3c4d`` (no '-', so part names parse)."""
    now = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{now}_{uuid.uuid4().hex[:8]}"


def sql_str(s: object) -> str:
    return "'" + str(s).replace("'", "''") + "'"


def _ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def duck_type(t: pa.DataType) -> str:
    """DuckDB type name of an Arrow type (the subset our row models use)."""
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return "VARCHAR"
    if pa.types.is_int64(t):
        return "BIGINT"
    if pa.types.is_int32(t):
        return "INTEGER"
    if pa.types.is_float64(t):
        return "DOUBLE"
    if pa.types.is_boolean(t):
        return "BOOLEAN"
    if pa.types.is_fixed_size_list(t):
        return f"{duck_type(t.value_type)}[{t.list_size}]"
    if pa.types.is_list(t):
        return f"{duck_type(t.value_type)}[]"
    if pa.types.is_struct(t):
        inner = ", ".join(f"{_ident(f.name)} {duck_type(f.type)}" for f in t)
        return f"STRUCT({inner})"
    if pa.types.is_timestamp(t):
        return "TIMESTAMPTZ"
    raise TypeError(f"no DuckDB type for {t}")


def copy_to_parquet(
    con: duckdb.DuckDBPyConnection,
    model: type,
    select_sql: str,
    dest: Path,
    order_by: str | None = None,
    row_group_size: int = 100_000,
) -> int:
    """Write a query's rows as one Parquet part with ``model``'s columns, types and schema metadata;
    returns the row count.

    DuckDB sorts out of core (within the connection's memory_limit) and hands the result over in
    record batches, one row group each, so a batch of tens of millions of annotations never sits in
    Python memory. The file itself is written by pyarrow rather than DuckDB's COPY: pyarrow cannot
    read DuckDB-written parts whose nested struct-of-lists column is null (``gt_box3d``), and this
    way every part carries the exact Arrow schema (fixed-size lists) that ``write_part`` gives.
    """
    schema = arrow_schema(model)
    cols = ", ".join(f"CAST({_ident(f.name)} AS {duck_type(f.type)}) AS {_ident(f.name)}" for f in schema)
    order = f" ORDER BY {order_by}" if order_by else ""
    # con.sql streams; an execute() result would be materialised before the first batch.
    reader = con.sql(f"SELECT {cols} FROM ({select_sql}) AS q{order}").to_arrow_reader(row_group_size)
    n = 0
    with pq.ParquetWriter(dest, schema, compression="zstd") as writer:
        for batch in reader:
            if batch.num_rows:
                writer.write_table(pa.Table.from_batches([batch]).cast(schema), row_group_size=row_group_size)
                n += batch.num_rows
    return n


def create_link_candidates(con: duckdb.DuckDBPyConnection, source: str, link_iou: float) -> None:
    """TEMP TABLE ``link_cand (nid, eid, iou)``: every pair of a ``new_ann`` box and an ``annotations`` box
    of another source on the same image and category, neither crowd, the existing one not itself linked,
    whose boxes overlap (intersection > 0) with 2D IoU >= ``link_iou``.

    Boxes are XYXY pixels. Instead of comparing every pair of an image and category (quadratic: 60K
    boxes of one image are 3.6G pairs), boxes meet in a multi-level grid over their top-left corners.
    A box's level is L with 2^(L-1) < longer side <= 2^L. IoU >= t implies, for the intersection's
    width iw, iw >= t * max(w) (the intersection is at most the shorter height times iw, the union at
    least either area) and iw <= w - |dx1| for the box whose x1 is smaller, so |dx1| <= (1 - t) * max(w)
    (< max(w) for any t <= 0, since the boxes overlap), the same for y; and each side ratio >= t, so the
    levels differ by at most D = ceil(log2(1/t)) (1 at the default 0.7; t <= 0: every level). At level
    lv, with r = min(1, 1 - t) * 2^lv (plus 1e-6 of it for rounding), an existing box enters the one
    cell of side r holding its corner, a new box the (at most 3x3) cells its corner's r-square covers,
    each at its own level and the D above; two boxes are compared at the larger one's level only. The
    pairs and IoU values are those of the full comparison, computed with the same expressions;
    non-finite or empty boxes (which ingest refuses) never link there. A group (image and category)
    with at most LINK_ALL_PAIRS_MAX new x existing pairs, the common case, compares them all (the
    join this replaced): cheaper than its grid cells; only larger groups (``link_big``) use the grid.
    """
    q = con.execute
    t = float(link_iou)
    src = sql_str(source)
    existing = f"SELECT * FROM annotations WHERE NOT iscrowd AND link_to IS NULL AND source <> {src}"
    # Groups (image, category) with more than LINK_ALL_PAIRS_MAX pairs; usually none.
    q(
        f"""CREATE OR REPLACE TEMP TABLE link_big AS
        WITH nc AS (SELECT image_id, category_id, count(*) AS k FROM new_ann WHERE NOT iscrowd GROUP BY ALL),
        ec AS (SELECT image_id, category_id, count(*) AS k FROM ({existing}) a JOIN nc USING (image_id, category_id)
               GROUP BY ALL)
        SELECT image_id, category_id, CAST(row_number() OVER () AS BIGINT) AS g
        FROM nc JOIN ec USING (image_id, category_id) WHERE nc.k * ec.k > {LINK_ALL_PAIRS_MAX}"""
    )
    big = q("SELECT count(*) FROM link_big").fetchone()[0] > 0
    small_new = "SELECT annotation_id, image_id, category_id, bbox_xyxy FROM new_ann WHERE NOT iscrowd"
    if big:
        # Its own statement, so that the big groups leave before the join (not after it, quadratically).
        q(f"""CREATE OR REPLACE TEMP TABLE link_small_new AS {small_new} AND NOT EXISTS (
              SELECT 1 FROM link_big b WHERE b.image_id = new_ann.image_id AND b.category_id = new_ann.category_id)""")
        small_new = "SELECT * FROM link_small_new"
    pairs = [
        f"""SELECT n.annotation_id AS nid, e.annotation_id AS eid, n.bbox_xyxy[1] AS nx1, n.bbox_xyxy[2] AS ny1,
               n.bbox_xyxy[3] AS nx2, n.bbox_xyxy[4] AS ny2, e.bbox_xyxy[1] AS ex1, e.bbox_xyxy[2] AS ey1,
               e.bbox_xyxy[3] AS ex2, e.bbox_xyxy[4] AS ey2
        FROM ({small_new}) n JOIN ({existing}) e ON n.image_id = e.image_id AND n.category_id = e.category_id"""
    ]
    if big:
        _link_grid_cells(con, existing, t)
        # A pair meets at the larger box's level: a new box's own cells with an existing box's entry at
        # that level (existing level <= new level), or a new box's upper entries with a larger box's own
        # cell; an existing box has one cell per level and a new box's cells differ, so no pair comes twice.
        pairs += [
            """SELECT n.id, e.id, n.x1, n.y1, n.x2, n.y2, e.x1, e.y1, e.x2, e.y2
            FROM (SELECT * FROM link_cells WHERE side = 'n') n JOIN (SELECT * FROM link_cells WHERE side = 'e') e
            USING (g, lv, cx, cy) WHERE n.lv = n.level""",
            """SELECT n.id, e.id, n.x1, n.y1, n.x2, n.y2, e.x1, e.y1, e.x2, e.y2
            FROM (SELECT * FROM link_cells WHERE side = 'n') n JOIN (SELECT * FROM link_cells WHERE side = 'e') e
            USING (g, lv, cx, cy) WHERE n.lv > n.level AND e.lv = e.level""",
        ]
    q(
        f"""CREATE TEMP TABLE link_cand AS
        WITH p AS ({" UNION ALL ".join(pairs)}),
        c AS (
            SELECT nid, eid,
                greatest(0.0, least(nx2, ex2) - greatest(nx1, ex1))
                    * greatest(0.0, least(ny2, ey2) - greatest(ny1, ey1)) AS inter,
                (nx2 - nx1) * (ny2 - ny1) AS area_n, (ex2 - ex1) * (ey2 - ey1) AS area_e
            FROM p)
        SELECT nid, eid, inter / (area_n + area_e - inter) AS iou FROM c
        WHERE inter > 0 AND inter / (area_n + area_e - inter) >= {t!r}"""
    )
    for name in ("link_cells", "link_small_new", "link_big"):
        q(f"DROP TABLE IF EXISTS {name}")


def _link_grid_cells(con: duckdb.DuckDBPyConnection, existing: str, t: float) -> None:
    """TEMP TABLE ``link_cells``: the grid entries of the boxes of the ``link_big`` groups (see
    :func:`create_link_candidates`): side n|e, id, group g, the box, its level, the entry's level lv
    and cell (cx, cy)."""
    q = con.execute
    valid = "isfinite(b[1]) AND isfinite(b[2]) AND isfinite(b[3]) AND isfinite(b[4]) AND b[3] > b[1] AND b[4] > b[2]"
    q(
        f"""CREATE OR REPLACE TEMP TABLE link_boxes AS
        WITH boxes AS (
            SELECT 'n' AS side, annotation_id AS id, g, bbox_xyxy AS b
            FROM new_ann JOIN link_big USING (image_id, category_id) WHERE NOT iscrowd
            UNION ALL
            SELECT 'e', annotation_id, g, bbox_xyxy FROM ({existing}) a JOIN link_big USING (image_id, category_id)),
        sized AS (
            SELECT side, id, g, b[1] AS x1, b[2] AS y1, b[3] AS x2, b[4] AS y2,
                   greatest(b[3] - b[1], b[4] - b[2]) AS m, CAST(ceil(log2(m)) AS INTEGER) AS l0
            FROM boxes WHERE {valid})
        -- the exact level, 2^(level-1) < m <= 2^level (log2 may round across a power of two)
        SELECT side, id, g, x1, y1, x2, y2,
               CASE WHEN m > pow(2.0, l0) THEN l0 + 1 WHEN m <= pow(2.0, l0 - 1) THEN l0 - 1 ELSE l0 END AS level
        FROM sized"""
    )
    lo, hi = q("SELECT min(level), max(level) FROM link_boxes").fetchone()
    span = (hi - lo) if lo is not None else 0
    # 1e-6: the IoU as computed may exceed the exact one by a few ulps, which must not cost a pair
    levels_up = min(span, max(0, math.ceil(-math.log2(t) + 1e-6))) if t > 0 else span
    reach = min(1.0, 1.0 - t) + 1e-6  # corner offsets reach at most this share of 2^level
    cell = f"({reach!r} * pow(2.0, lv))"
    q(
        f"""CREATE OR REPLACE TEMP TABLE link_cells AS
        WITH lv AS (SELECT *, unnest(generate_series(level, level + {int(levels_up)})) AS lv FROM link_boxes),
        e AS (SELECT side, id, g, x1, y1, x2, y2, level, lv, CAST(floor(x1 / {cell}) AS BIGINT) AS cx,
                     CAST(floor(y1 / {cell}) AS BIGINT) AS cy FROM lv WHERE side = 'e'),
        nx AS (SELECT *, {reach!r} * pow(2.0, lv) AS r,
                      unnest(generate_series(CAST(floor((x1 - r) / {cell}) AS BIGINT),
                                             CAST(floor((x1 + r) / {cell}) AS BIGINT))) AS cx
               FROM lv WHERE side = 'n')
        SELECT * FROM e
        UNION ALL
        SELECT side, id, g, x1, y1, x2, y2, level, lv, cx,
               unnest(generate_series(CAST(floor((y1 - r) / {cell}) AS BIGINT),
                                      CAST(floor((y1 + r) / {cell}) AS BIGINT))) AS cy
        FROM nx"""
    )
    q("DROP TABLE link_boxes")


def recover(ws: Workspace) -> int:
    """Remove parts of ingest batches that never committed (no IngestBatchRow) and stale staging
    folders. Returns the number of parts removed. Call with the ingest lock held."""
    committed = set(ws.read("ingest_batches").column("ingest_batch").to_pylist())
    removed = 0
    for table in TABLES:
        d = ws.table_dir(table)
        if not d.exists():
            continue
        for p in d.glob("ingest-*.parquet"):
            m = PART_RE.match(p.name)
            if m and m.group(1) not in committed:
                partsums.remove(p)
                removed += 1
    for d in ws.tmp_dir.glob("ingest-*"):
        if d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
    return removed


@dataclass
class CommitResult:
    """What a commit wrote. ``images_resolved`` / ``annotations_resolved``: the file's images and
    annotations now in the workspace, added by this batch or already there (a re-ingest)."""

    committed: bool
    images_added: int
    image_sources_added: int
    annotations_added: int
    annotations_linked: int
    categories_added: int
    rows_skipped: int
    errors: list[ErrorRow]
    images_resolved: int = 0
    annotations_resolved: int = 0


class Transaction:
    """Staging area and commit of one ingest. Use as a context manager; the staging folder is
    removed on exit whether or not the commit happened."""

    def __init__(self, ws: Workspace, config: Config, kind: str, source: str, file: Path, split: str):
        self.ws = ws
        self.config = config
        self.kind = kind
        self.source = source
        self.split = split
        self.file = str(file)
        self.batch = new_batch_id()
        self.dir = ws.tmp_dir / f"ingest-{self.batch}"
        self._parts: dict[str, int] = {}
        self._lock: AbstractContextManager[None] | None = None
        self._errors: list[tuple[str, str, str]] = []
        self.flush_rows = int(config["ingest"].flush_rows)
        # Records of the file read by the image and annotation passes (good and bad alike).
        self.records_seen = {"images": 0, "annotations": 0}
        # Oddities that skip no row (two categories of the file merged into one): reported, not recorded.
        self.warnings: list[str] = []

    def __enter__(self) -> Transaction:
        self.ws.tmp_dir.mkdir(parents=True, exist_ok=True)
        lock = workspace_lock(self.ws, f"ingest {self.kind} {self.file} --source {self.source}", wait=True)
        lock.__enter__()
        self._lock = lock
        try:
            recover(self.ws)
            self.dir.mkdir(parents=True)
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        self._release()

    def _release(self) -> None:
        if self._lock is not None:
            lock, self._lock = self._lock, None
            lock.__exit__(None, None, None)

    def note(self) -> dict[str, str]:
        """What the checksum sidecars of this batch's parts record: enough to ingest it again should a
        part be damaged (no stage can recompute ingested rows)."""
        return {"ingest_batch": self.batch, "kind": self.kind, "source": self.source, "file": self.file,
                "split": self.split}

    # -- staging --------------------------------------------------------------------------------
    def stage(self, name: str, table: pa.Table) -> None:
        """Write one staging part of ``name`` (images | annotations | errors)."""
        if table.num_rows == 0:
            return
        n = self._parts.get(name, 0)
        self._parts[name] = n + 1
        d = self.dir / name
        d.mkdir(exist_ok=True)
        pq.write_table(table, d / f"{n:06d}.parquet", compression="lz4")

    def error(self, key: str, kind: str, message: str) -> None:
        """Record a skipped row; ``message`` is prefixed with the annotation file's path."""
        self._errors.append((key, kind, f"{self.file}: {message}"))
        if len(self._errors) >= self.flush_rows:
            self.flush_errors()

    def errors_many(self, keys: Iterable[str], kind: str, messages: Iterable[str]) -> None:
        for k, m in zip(keys, messages, strict=True):
            self.error(k, kind, m)

    def flush_errors(self) -> None:
        if self._errors:
            key, kind, msg = zip(*self._errors, strict=True)
            self.stage("errors", pa.table([list(key), list(kind), list(msg)], schema=STAGED_ERRORS))
            self._errors = []

    def _staged(self, con: duckdb.DuckDBPyConnection, name: str, schema: pa.Schema) -> None:
        d = self.dir / name
        if d.exists() and any(d.glob("*.parquet")):
            con.execute(
                f"CREATE TEMP VIEW s_{name} AS SELECT * FROM read_parquet({sql_str(d / '*.parquet')})"
            )
        else:
            con.register(f"s_{name}_empty", schema.empty_table())
            con.execute(f"CREATE TEMP VIEW s_{name} AS SELECT * FROM s_{name}_empty")

    # -- commit ---------------------------------------------------------------------------------
    def commit(self, categories: pa.Table) -> CommitResult:
        """Resolve, dedupe, link and write everything staged; see the module docstring."""
        self.flush_errors()
        icfg = self.config["ingest"]
        shard_size = int(self.config.workspace.shard_size)
        con = self.ws.connect()
        try:
            tmp = self.dir / "duckdb"
            tmp.mkdir(exist_ok=True)
            con.execute(f"SET memory_limit = {sql_str(icfg.memory_limit)}")
            con.execute(f"SET temp_directory = {sql_str(tmp)}")
            # Every write that needs an order says ORDER BY; the rest may stream out of order.
            con.execute("SET preserve_insertion_order = false")
            # Partitioned writes buffer rows per partition; flush early so the split stays small.
            con.execute("SET partitioned_write_flush_threshold = 65536")
            for name, schema in (
                ("images", STAGED_IMAGES),
                ("annotations", STAGED_ANNOTATIONS),
                ("errors", STAGED_ERRORS),
            ):
                self._staged(con, name, schema)
            return self._commit(
                con, categories, shard_size, float(icfg.link_iou), int(icfg.annotations_per_part)
            )
        finally:
            con.close()

    def _commit(
        self,
        con: duckdb.DuckDBPyConnection,
        categories: pa.Table,
        shard_size: int,
        link_iou: float,
        per_part: int,
    ) -> CommitResult:
        src, f = sql_str(self.source), sql_str(self.file)
        prefix = sql_str(self.source + ":")
        q = con.execute

        # Only narrow key tables are materialised; the wide staged rows are read from the staging
        # Parquet when the final parts are written, so memory does not grow with the row count.
        # Images: one per file identity. A second record of the same file in this file is skipped.
        q(
            "CREATE TEMP TABLE img_ranked AS SELECT idx, source_image_id, file_key, file_name, "
            "row_number() OVER w AS dup_rank, first_value(source_image_id) OVER w AS first_sid "
            "FROM s_images WINDOW w AS (PARTITION BY file_key ORDER BY idx)"
        )
        (max_shard,) = q("SELECT coalesce(max(shard), -1) FROM images").fetchone()
        q(
            f"""CREATE TEMP TABLE imap AS
            WITH j AS (
                SELECT u.*, e.image_id AS existing_id, e.shard AS existing_shard
                FROM img_ranked u LEFT JOIN (SELECT file_key, image_id, shard FROM images) e USING (file_key)
                WHERE u.dup_rank = 1),
            k AS (SELECT j.*, existing_id IS NULL AS is_new,
                         coalesce(existing_id, {prefix} || source_image_id) AS image_id FROM j),
            c AS (SELECT k.*, is_new AND image_id IN (SELECT image_id FROM images) AS conflict FROM k)
            SELECT c.* EXCLUDE (dup_rank, first_sid, existing_id, existing_shard),
                CAST(CASE WHEN is_new THEN {int(max_shard) + 1}
                    + (row_number() OVER (PARTITION BY is_new AND NOT conflict ORDER BY idx) - 1)
                      // {shard_size}
                    ELSE existing_shard END AS BIGINT) AS shard
            FROM c"""
        )
        q(
            f"""CREATE TEMP TABLE sql_errors AS
            SELECT {prefix} || source_image_id AS key, 'duplicate_image_file' AS kind,
                   {f} || ': image ' || source_image_id || ' (' || file_name || ') is the same file as image '
                   || first_sid || '; skipped' AS message
            FROM img_ranked WHERE dup_rank > 1
            UNION ALL
            SELECT image_id, 'image_id_conflict',
                   {f} || ': image ' || source_image_id || ' (' || file_name || '): image id ' || image_id
                   || ' already names a different file in the workspace; skipped'
            FROM imap WHERE conflict"""
        )
        q("DELETE FROM imap WHERE conflict")

        # Annotations: first occurrence of each id, on a kept image, not already in the workspace.
        q(
            """CREATE TEMP TABLE dup_ann AS
            SELECT idx, annotation_id, source_annotation_id FROM s_annotations
            WHERE hash(annotation_id) IN (
                -- grouping 8-byte hashes, not the id strings: a quarter of the memory; the window
                -- below then compares the real ids, so a hash collision costs nothing but time
                SELECT hash(annotation_id) FROM s_annotations GROUP BY 1 HAVING count(*) > 1)
            QUALIFY row_number() OVER (PARTITION BY annotation_id ORDER BY idx) > 1"""
        )
        q(
            f"""INSERT INTO sql_errors
            SELECT annotation_id, 'duplicate_annotation_id',
                   {f} || ': annotation ' || source_annotation_id
                   || ' appears more than once; later copies skipped'
            FROM dup_ann
            UNION ALL
            SELECT annotation_id, 'image_skipped',
                   {f} || ': annotation ' || source_annotation_id || ' skipped because its image '
                   || source_image_id || ' was skipped'
            FROM s_annotations a
            WHERE NOT EXISTS (SELECT 1 FROM imap m WHERE m.source_image_id = a.source_image_id)
              AND NOT EXISTS (SELECT 1 FROM dup_ann d WHERE d.idx = a.idx)"""
        )
        # Annotation ids carry their source, so only this source's existing rows can collide. The
        # same id on the same image is a re-ingest (skipped quietly); on another image it is a clash
        # of two files' ids, which must not silently drop an object.
        q(
            f"""CREATE TEMP TABLE old_ann AS
            SELECT a.idx, a.annotation_id, a.source_annotation_id, m.image_id, e.image_id AS existing_image
            FROM s_annotations a JOIN imap m USING (source_image_id) JOIN annotations e USING (annotation_id)
            WHERE e.source = {src}"""
        )
        q(
            f"""INSERT INTO sql_errors
            SELECT annotation_id, 'annotation_id_conflict',
                   {f} || ': annotation ' || source_annotation_id || ' (image ' || image_id
                   || '): the workspace already has annotation ' || annotation_id || ' on image '
                   || existing_image || '; skipped'
            FROM old_ann WHERE image_id <> existing_image"""
        )
        q(
            """CREATE TEMP VIEW new_ann AS
            SELECT a.*, m.image_id, m.shard
            FROM s_annotations a JOIN imap m USING (source_image_id)
            WHERE NOT EXISTS (SELECT 1 FROM dup_ann d WHERE d.idx = a.idx)
              AND NOT EXISTS (SELECT 1 FROM old_ann o WHERE o.idx = a.idx)"""
        )
        linked = self._link(con, link_iou)

        # Errors: every skipped row is reported; the table gets each (key, kind) once, and not again
        # when the same file is ingested twice.
        q(
            """CREATE TEMP TABLE all_errors AS
            SELECT key, kind, message FROM s_errors UNION ALL SELECT key, kind, message FROM sql_errors"""
        )
        q(
            f"""CREATE TEMP TABLE new_errors AS
            SELECT '{STAGE}' AS stage, key, kind, message, {f} AS file, CAST(NULL AS BIGINT) AS shard
            FROM all_errors a
            WHERE NOT EXISTS (SELECT 1 FROM errors e
                              WHERE e.stage = '{STAGE}' AND e.key = a.key AND e.kind = a.kind)
            QUALIFY row_number() OVER (PARTITION BY key, kind ORDER BY message) = 1"""
        )
        q(
            f"""CREATE TEMP VIEW new_sources AS
            SELECT s.*, m.image_id, m.shard FROM s_images s JOIN imap m USING (source_image_id)
            WHERE NOT EXISTS (SELECT 1 FROM image_sources x
                              WHERE x.image_id = m.image_id AND x.source = {src})"""
        )
        counts = {
            name: q(f"SELECT count(*) FROM {sql}").fetchone()[0]
            for name, sql in (
                ("images", "imap WHERE is_new"),
                ("image_sources", "new_sources"),
                ("annotations", "new_ann"),
                ("errors", "new_errors"),
                ("all_errors", "all_errors"),
                ("images_resolved", "imap"),
                ("annotations_old", "old_ann WHERE image_id = existing_image"),
            )
        }
        report_errors = self._report_errors(con)
        result = CommitResult(
            committed=False,
            images_added=counts["images"],
            image_sources_added=counts["image_sources"],
            annotations_added=counts["annotations"],
            annotations_linked=linked,
            categories_added=categories.num_rows,
            rows_skipped=counts["all_errors"],
            errors=report_errors,
            images_resolved=counts["images_resolved"],
            annotations_resolved=counts["annotations"] + counts["annotations_old"],
        )
        if (
            not any(counts[k] for k in ("images", "image_sources", "annotations", "errors"))
            and not categories.num_rows
        ):
            return result

        final = self.dir / "final"
        final.mkdir()
        b = sql_str(self.batch)
        parts: list[tuple[str, Path, str]] = []

        def part(table: str, n: int | None) -> tuple[Path, str]:
            name = f"ingest-{self.batch}.parquet" if n is None else f"ingest-{self.batch}-{n}.parquet"
            return final / f"{table}-{name}", name

        if counts["images"]:
            dest, name = part("images", 0)
            copy_to_parquet(
                con,
                ImageRow,
                f"SELECT s.*, m.image_id, m.shard, {b} AS ingest_batch "
                "FROM s_images s JOIN imap m USING (source_image_id) WHERE m.is_new",
                dest,
                "shard, idx",
            )
            parts.append(("images", dest, name))
        if counts["image_sources"]:
            dest, name = part("image_sources", 0)
            copy_to_parquet(
                con,
                ImageSourceRow,
                f"SELECT *, {src} AS source, {sql_str(self.split)} AS split, {b} AS ingest_batch "
                "FROM new_sources",
                dest,
                "shard, idx",
            )
            parts.append(("image_sources", dest, name))
        if categories.num_rows:
            dest, name = part("category_sources", 0)
            con.register("new_categories", categories)
            copy_to_parquet(
                con,
                CategorySourceRow,
                "SELECT * FROM new_categories",
                dest,
                "category_id, source_category_id",
            )
            parts.append(("category_sources", dest, name))
        if counts["annotations"]:
            for n, select in enumerate(self._annotation_parts(con, per_part)):
                dest, name = part("annotations", n)
                copy_to_parquet(
                    con,
                    AnnotationRow,
                    f"SELECT *, {src} AS source, {b} AS ingest_batch FROM ({select})",
                    dest,
                    "shard, image_id, idx",
                    ANNOTATION_ROW_GROUP,
                )
                parts.append(("annotations", dest, name))
        if counts["errors"]:
            dest, name = part("errors", None)
            copy_to_parquet(con, ErrorRow, "SELECT * FROM new_errors", dest, "kind, key")
            parts.append(("errors", dest, name))
        known = dict(q("SELECT source, dataset_id FROM sources").fetchall())
        if self.source not in known:
            # Under the ingest lock and committed with the batch: a source's id is fixed once, never reused.
            dest, name = part("sources", None)
            row = SourceRow(source=self.source, dataset_id=assign_dataset_id(known, self.source),
                            ingest_batch=self.batch)
            pq.write_table(rows_to_table(SourceRow, [row]), dest, compression="zstd")
            parts.append(("sources", dest, name))

        note = self.note()
        for table, dest, name in parts:
            partsums.commit(dest, self.ws.ensure_table(table) / name, note)
        marker = IngestBatchRow(
            ingest_batch=self.batch,
            kind=self.kind,
            source=self.source,
            file=self.file,
            images_added=counts["images"],
            annotations_added=counts["annotations"],
            rows_skipped=counts["all_errors"],
        )
        self.ws.write_part(
            "ingest_batches",
            f"ingest-{self.batch}.parquet",
            pa.Table.from_pylist([marker.model_dump(mode="json")], schema=arrow_schema(IngestBatchRow)),
        )
        self.ws.refresh_catalog()
        result.committed = True
        return result

    def _link(self, con: duckdb.DuckDBPyConnection, link_iou: float) -> int:
        """Fill table ``links`` (nid → eid): the earlier source's annotation of the same object.

        Candidates (:func:`create_link_candidates`): same image and category, other source, neither
        crowd, the existing one canonical (not itself linked), IoU >= link_iou. Matching is one-to-one:
        rounds of mutual best matches (best IoU both ways, ties by id), so two new boxes never collapse
        onto one existing object.
        """
        q = con.execute
        create_link_candidates(con, self.source, link_iou)
        q("CREATE TEMP TABLE links (nid VARCHAR, eid VARCHAR, iou DOUBLE)")
        for _ in range(LINK_ROUNDS):
            q(
                """INSERT INTO links
                WITH open AS (
                    SELECT * FROM link_cand c
                    -- two anti-joins, not one on "nid = ... OR eid = ...", which is a nested loop
                    WHERE NOT EXISTS (SELECT 1 FROM links l WHERE l.nid = c.nid)
                      AND NOT EXISTS (SELECT 1 FROM links l WHERE l.eid = c.eid)),
                r AS (SELECT *, row_number() OVER (PARTITION BY nid ORDER BY iou DESC, eid) AS rn,
                                row_number() OVER (PARTITION BY eid ORDER BY iou DESC, nid) AS re FROM open)
                SELECT nid, eid, iou FROM r WHERE rn = 1 AND re = 1"""
            )
            remaining = q(
                "SELECT count(*) FROM link_cand c WHERE NOT EXISTS (SELECT 1 FROM links l WHERE l.nid = c.nid) "
                "AND NOT EXISTS (SELECT 1 FROM links l WHERE l.eid = c.eid)"
            ).fetchone()[0]
            if not remaining:
                break
        added = q("SELECT count(*) FROM links").fetchone()[0]
        return int(added)

    def _annotation_parts(self, con: duckdb.DuckDBPyConnection, per_part: int) -> list[str]:
        """SELECTs of the committed annotation parts: shard ranges of about ``per_part`` rows each
        (a shard is never split), with ``link_to`` filled in.

        With several parts, the rows are first scattered into one staging file per part (a
        partitioned write streams, it does not sort), so each part's sort holds only its own rows:
        the commit's memory is bounded by the part size, not by the size of the batch.
        """
        rows = con.execute("SELECT shard, count(*) AS n FROM new_ann GROUP BY 1 ORDER BY 1").fetchnumpy()
        shards, n = rows["shard"].astype(np.int64), rows["n"].astype(np.int64)
        part_of = (np.cumsum(n) - n) // per_part
        linked = "SELECT a.*, l.eid AS link_to FROM new_ann a LEFT JOIN links l ON l.nid = a.annotation_id"
        if part_of[-1] == 0:
            return [linked]
        con.register("shard_part", pa.table({"shard": shards, "part": part_of}))
        out = self.dir / "annotation_parts"
        con.execute(
            f"COPY (SELECT x.*, p.part FROM ({linked}) x JOIN shard_part p USING (shard)) "
            f"TO {sql_str(out)} (FORMAT parquet, PARTITION_BY (part), ROW_GROUP_SIZE 16384)"
        )
        return [
            f"SELECT * EXCLUDE (part) FROM read_parquet({sql_str(out / f'part={k}' / '*.parquet')})"
            for k in range(int(part_of[-1]) + 1)
        ]

    def _report_errors(self, con: duckdb.DuckDBPyConnection) -> list[ErrorRow]:
        from datagen.ingest.report import REPORT_ERROR_CAP

        rows = con.execute(f"SELECT key, kind, message FROM all_errors LIMIT {REPORT_ERROR_CAP}").fetchall()
        return [ErrorRow(stage=STAGE, key=k, kind=kind, message=m, file=self.file) for k, kind, m in rows]
