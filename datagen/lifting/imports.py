"""Candidates computed elsewhere (a model run as its own job on a GPU cluster), imported as rows of
``candidates_raw``, and the writer a model's own script calls.

File format: JSONL (one JSON object per line) or Parquet (one row per box), one row per predicted
box. Frames and units are the workspace's: camera frame x right, y down, z forward, metres; 2D boxes
XYXY in pixels of the original image.

- The object, one of: ``annotation_id`` (ours, ``coco:397133``); ``source_annotation_id`` with
  ``--source`` (the source file's own id); ``image_id`` (ours, or the source's own image id with
  ``--source``) and ``bbox2D`` (XYXY px of the original image), matched to the image's objects by
  2D IoU (Hungarian, one row per object, IoU >= ``min_iou``, default 0.5).
- The box, one of (first present wins): Omni3D ``center_cam`` (3), ``dimensions`` (W, H, L) and
  ``R_cam`` (3 x 3, columns = the box's local axes); ``box10`` = [cx, cy, cz, W, H, L, qw, qx, qy,
  qz]; ``bbox3D_cam`` (8 corners, Omni3D order).
- Optional ``score`` (kept as diagnostic ``import_score``) and ``K`` (3 x 3, pixels of the original
  image: the camera the box was predicted in). A box with a K other than the workspace's is moved
  to the workspace's camera so that it looks the same in the image
  (:func:`datagen.geometry.camera.rebase_boxes_intrinsics`).

Rows become ``candidates_raw`` parts of their own, ``import-<generator>-<content hash>-<shard>.parquet``,
so a rerun of the ``candidates`` stage never touches them, and the same file imported twice adds
nothing (its hash names its parts). The planner fingerprints such parts of a shard stage's input
tables, so an import makes ``translate`` and everything after it stale for the shards it touched.
One candidate per (annotation, generator): a second row for the same pair in one file is a
``duplicate`` error, and a pair imported before (by another file) is an ``exists`` error unless
``replace`` (the older import part is rewritten without it). Bad rows (unknown object, degenerate
box, rotation that is not orthonormal, NaN, unmatched 2D box) are ``errors`` rows (stage
``import``) naming the file and line; the good rows are kept.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datagen.engine.contract import RowError
from datagen.geometry.boxes import box_corners, canonicalize, corners_to_box, quat_to_matrix
from datagen.geometry.camera import rebase_boxes_intrinsics, scale_intrinsics
from datagen.lifting.matching import match_by_iou
from datagen.sqltext import sql_str
from datagen.store import Workspace, safe_name
from schemas import ErrorRow, RawCandidateRow, rows_to_table

__all__ = ["IMPORT_STAGE", "CandidateImportError", "ImportReport", "import_candidates", "parse_box",
           "read_candidate_rows", "write_candidates"]

IMPORT_STAGE = "import"  # the ``stage`` of import errors and the prefix of import parts
OBJECT_KEYS = ("annotation_id", "source_annotation_id", "image_id")
BOX_KEYS = ("center_cam", "box10", "bbox3D_cam")


class CandidateImportError(ValueError):
    """An import that cannot start: a missing or unreadable file, a name the candidates stage computes."""


@dataclass
class ImportReport:
    """What an import did: rows read, candidates written / replaced, files already imported, error
    rows (by kind), and the parts written."""

    generator: str
    rows_read: int = 0
    imported: int = 0
    replaced: int = 0
    already_imported: list[str] = field(default_factory=list)
    errors: int = 0
    error_kinds: dict[str, int] = field(default_factory=dict)
    parts: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


# -- writing -----------------------------------------------------------------------------------------
def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def write_candidates(rows: Iterable[Mapping[str, Any]], path: str | Path) -> Path:
    """Write candidate rows (mappings in the import format; numpy arrays are fine) to ``path``:
    ``.jsonl`` (or ``.json``, one object per line) or ``.parquet``. Each row must name its object
    and carry one box form; a row that does not is a ValueError naming its index."""
    path = Path(path)
    out = []
    for i, r in enumerate(rows):
        row = {k: _plain(v) for k, v in dict(r).items() if v is not None}
        if not any(k in row for k in OBJECT_KEYS):
            raise ValueError(f"row {i}: no object key (one of {OBJECT_KEYS})")
        if "image_id" in row and "bbox2D" not in row and not ({"annotation_id", "source_annotation_id"} & set(row)):
            raise ValueError(f"row {i}: image_id needs bbox2D")
        if not any(k in row for k in BOX_KEYS):
            raise ValueError(f"row {i}: no box (one of {BOX_KEYS})")
        out.append(row)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    if path.suffix == ".parquet":
        pq.write_table(pa.Table.from_pylist(out), tmp)
    elif path.suffix in (".jsonl", ".json"):
        tmp.write_bytes(b"".join(orjson.dumps(r) + b"\n" for r in out))
    else:
        raise ValueError(f"{path}: write .jsonl or .parquet")
    tmp.replace(path)
    return path


# -- reading and parsing -----------------------------------------------------------------------------
def read_candidate_rows(path: Path) -> Iterator[tuple[int, dict[str, Any] | RowError]]:
    """(line number from 1, row or the RowError of an unreadable line) of a JSONL or Parquet file."""
    if path.suffix == ".parquet":
        try:
            t = pq.read_table(path)
        except Exception as e:  # noqa: BLE001 - any reader failure is the file's problem
            raise CandidateImportError(f"{path}: not a readable Parquet file: {e}") from None
        for i, r in enumerate(t.to_pylist(), 1):
            yield i, {k: v for k, v in r.items() if v is not None}
        return
    with open(path, "rb") as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                # Python's json, not orjson: it reads NaN and Infinity (as json.dumps writes them), so a
                # NaN box is that row's error, not the whole file's.
                r = json.loads(line)
            except ValueError as e:
                yield i, RowError("bad_json", f"{path}:{i}: not a JSON object: {e}")
                continue
            yield i, (r if isinstance(r, dict) else RowError("bad_json", f"{path}:{i}: not a JSON object"))


def _array(row: Mapping[str, Any], key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        a = np.asarray(row[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise RowError("bad_value", f"{where}: {key} is not numeric: {row[key]!r}") from None
    if a.shape != shape:
        raise RowError("bad_value", f"{where}: {key} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise RowError("nan", f"{where}: {key} holds NaN or infinity: {a.ravel().tolist()}")
    return a


def parse_box(row: Mapping[str, Any], where: str, rot_tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(center (3,) m, dimensions (W, H, L), R (3, 3)) of an import row; RowError (kinds ``no_box``,
    ``bad_value``, ``nan``, ``degenerate_box``, ``bad_rotation``) naming ``where`` otherwise."""
    if "center_cam" in row:
        c = _array(row, "center_cam", (3,), where)
        if "dimensions" not in row or "R_cam" not in row:
            raise RowError("bad_value", f"{where}: center_cam needs dimensions and R_cam")
        d = _array(row, "dimensions", (3,), where)
        R = _array(row, "R_cam", (3, 3), where)
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > rot_tol or np.linalg.det(R) < 0:
            raise RowError("bad_rotation", f"{where}: R_cam is not a rotation (|R^T R - I| = {err:.3g}, "
                           f"det = {np.linalg.det(R):.3g})")
    elif "box10" in row:
        v = _array(row, "box10", (10,), where)
        if np.linalg.norm(v[6:]) < 1e-9:
            raise RowError("bad_rotation", f"{where}: box10 quaternion is zero")
        c, d, R = v[:3], v[3:6], quat_to_matrix(v[6:])
    elif "bbox3D_cam" in row:
        corners = _array(row, "bbox3D_cam", (8, 3), where)
        c, d, R = corners_to_box(corners)
        if np.all(d > 0):
            # corners_to_box re-orthonormalises; corners of no cuboid (skewed, shuffled) differ from its box's.
            gap = float(np.abs(box_corners(c, d, R) - corners).max())
            if gap > 0.01 * float(d.max()) + 1e-6:
                raise RowError("bad_rotation", f"{where}: bbox3D_cam corners are not a cuboid in Omni3D order "
                               f"(off by {gap:.3g} m)")
    else:
        raise RowError("no_box", f"{where}: no box (one of {', '.join(BOX_KEYS)})")
    if not np.all(d > 1e-4):
        raise RowError("degenerate_box", f"{where}: dimensions {d.tolist()} must all be > 0")
    if c[2] <= 0:
        raise RowError("degenerate_box", f"{where}: centre {c.tolist()} is behind the camera")
    return c, d, R


# -- the import ------------------------------------------------------------------------------------
@dataclass
class _Lookup:
    """What an import resolves against, from the workspace's tables."""

    objects: dict[str, dict]
    canonical: dict[str, str]  # any annotation id -> its object (linked annotations to the canonical one)
    by_source: dict[tuple[str, str], str]  # (source, source annotation id) -> annotation id
    image_of_source: dict[tuple[str, str], str]  # (source, source image id) -> image id
    objects_of_image: dict[str, list[str]]
    images: dict[str, dict]
    geometry: dict[str, dict]
    points: dict[str, tuple[int, float]]


def _lookup(ws: Workspace) -> _Lookup:
    objects = {r["annotation_id"]: r for r in ws.query(
        "SELECT annotation_id, image_id, shard, bbox_xyxy, category_id FROM objects").to_pylist()}
    anns = ws.query("SELECT annotation_id, source, source_annotation_id, link_to FROM annotations").to_pylist()
    canonical = {a["annotation_id"]: (a["link_to"] or a["annotation_id"]) for a in anns}
    by_source = {(a["source"], str(a["source_annotation_id"])): a["annotation_id"] for a in anns}
    image_of_source = {(r["source"], str(r["source_image_id"])): r["image_id"] for r in ws.query(
        "SELECT image_id, source, source_image_id FROM image_sources").to_pylist()}
    per_image: dict[str, list[str]] = {}
    for aid, o in objects.items():
        per_image.setdefault(o["image_id"], []).append(aid)
    images = {r["image_id"]: r for r in ws.query("SELECT image_id, width, height FROM images").to_pylist()}
    geometry = {r["image_id"]: r for r in ws.query(
        "SELECT image_id, K_px, working_width, working_height FROM geometry").to_pylist()}
    points = {r["annotation_id"]: (int(r["n_points"]), float(r["occlusion_ratio"])) for r in ws.query(
        "SELECT annotation_id, n_points, occlusion_ratio FROM object_points").to_pylist()}
    return _Lookup(objects, canonical, by_source, image_of_source, per_image, images, geometry, points)


def _original_K(lk: _Lookup, image_id: str) -> np.ndarray | None:
    """The workspace's K in pixels of the original image (None before the geometry stage ran)."""
    geo, img = lk.geometry.get(image_id), lk.images.get(image_id)
    if geo is None or img is None:
        return None
    return scale_intrinsics(np.asarray(geo["K_px"], dtype=np.float64), img["width"] / geo["working_width"],
                            img["height"] / geo["working_height"])


def _file_hash(path: Path) -> str:
    h = hashlib.blake2b(digest_size=8)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _existing(ws: Workspace, generator: str) -> dict[str, str]:
    """candidate_id -> part file name of every ``candidates_raw`` row of ``generator``."""
    parts = ws.parts("candidates_raw")
    if not parts:
        return {}
    files = "[" + ", ".join(sql_str(p) for p in parts) + "]"
    t = ws.query(f"SELECT candidate_id, filename FROM read_parquet({files}, filename = true) WHERE generator = ?",
                 [generator])
    return {c: Path(f).name for c, f in zip(t["candidate_id"].to_pylist(), t["filename"].to_pylist(), strict=True)}


def import_candidates(ws: Workspace, generator: str, files: Iterable[str | Path], source: str | None = None,
                      replace: bool = False, min_iou: float = 0.5, computed: Iterable[str] = ()) -> ImportReport:
    """Import candidate files of ``generator`` into ``ws`` (see the module docstring for the format).

    ``computed``: generator names the ``candidates`` stage produces in this workspace; importing
    under one of them is refused (its rows would collide with the stage's). Returns the report;
    raises CandidateImportError when a file is missing or unreadable, or the name is refused.
    """
    if not generator or safe_name(generator) != generator or generator.startswith("-"):
        raise CandidateImportError(f"generator name {generator!r}: use letters, digits, '.', '_' and '-'")
    if generator in set(computed):
        raise CandidateImportError(f"generator {generator!r} is computed by the candidates stage here "
                                   "(candidates.generators); import under another name")
    paths = [Path(f) for f in files]
    for p in paths:
        if not p.is_file():
            raise CandidateImportError(f"{p}: no such file")
        if p.suffix not in (".jsonl", ".json", ".parquet"):
            raise CandidateImportError(f"{p}: import reads .jsonl or .parquet files")
    rep = ImportReport(generator)
    lk = _lookup(ws)
    existing = _existing(ws, generator)
    for path in paths:
        _import_file(ws, lk, path, generator, source, replace, min_iou, existing, rep)
    ws.refresh_catalog()
    return rep


def _import_file(ws: Workspace, lk: _Lookup, path: Path, generator: str, source: str | None, replace: bool,
                 min_iou: float, existing: dict[str, str], rep: ImportReport) -> None:
    base = f"{IMPORT_STAGE}-{safe_name(generator)}-{_file_hash(path)}"
    done = any(ws.ensure_table("candidates_raw").glob(f"{base}-*.parquet"))
    if done or (ws.ensure_table("errors") / f"{base}.parquet").exists():
        rep.already_imported.append(str(path))
        return
    errors: list[ErrorRow] = []

    def fail(line: int, e: RowError) -> None:
        errors.append(ErrorRow(stage=IMPORT_STAGE, key=f"{path.name}:{line}", kind=e.kind, message=str(e)[:2000],
                               file=str(path)))

    resolved: list[tuple[int, str, dict]] = []  # (line, annotation id, row)
    by_image: dict[str, list[tuple[int, dict]]] = {}  # rows to match by 2D box
    for line, row in read_candidate_rows(path):
        rep.rows_read += 1
        if isinstance(row, RowError):
            fail(line, row)
            continue
        where = f"{path}:{line}"
        try:
            if "annotation_id" in row:
                aid = lk.canonical.get(str(row["annotation_id"]), str(row["annotation_id"]))
                if aid not in lk.objects:
                    raise RowError("unknown_object", f"{where}: annotation {row['annotation_id']!r} is no object of "
                                   "this workspace")
            elif "source_annotation_id" in row:
                if source is None:
                    raise RowError("unknown_object", f"{where}: source_annotation_id needs --source")
                sid = str(row["source_annotation_id"])
                aid = lk.canonical.get(lk.by_source.get((source, sid), f"{source}:{sid}"), "")
                if aid not in lk.objects:
                    raise RowError("unknown_object", f"{where}: no object with {source} annotation id {sid!r}")
            elif "image_id" in row and "bbox2D" in row:
                img = str(row["image_id"])
                if source is not None and (source, img) in lk.image_of_source:
                    img = lk.image_of_source[(source, img)]
                if img not in lk.images:
                    raise RowError("unknown_object", f"{where}: image {row['image_id']!r} is not in this workspace")
                _array(row, "bbox2D", (4,), where)
                by_image.setdefault(img, []).append((line, row))
                continue
            else:
                raise RowError("unknown_object", f"{where}: no object key (annotation_id, source_annotation_id "
                               "with --source, or image_id + bbox2D)")
            resolved.append((line, aid, row))
        except RowError as e:
            fail(line, e)
    for img, rows in by_image.items():
        aids = lk.objects_of_image.get(img, [])
        gt = np.array([lk.objects[a]["bbox_xyxy"] for a in aids], dtype=np.float64).reshape(-1, 4)
        pred = np.array([r["bbox2D"] for _, r in rows], dtype=np.float64).reshape(-1, 4)
        matched = {p: g for p, g, _ in match_by_iou(pred, gt, min_iou)}
        for i, (line, row) in enumerate(rows):
            if i in matched:
                resolved.append((line, aids[matched[i]], row))
            else:
                fail(line, RowError("unmatched", f"{path}:{line}: bbox2D {row['bbox2D']} of image {img} overlaps no "
                                    f"object by IoU >= {min_iou} (or a better-matching row took it)"))
    new_rows: dict[int, list[RawCandidateRow]] = {}
    seen: dict[str, int] = {}
    replaced_in: dict[str, set[str]] = {}
    for line, aid, row in sorted(resolved, key=lambda x: x[0]):
        where = f"{path}:{line}"
        cid = f"{aid}|{generator}"
        try:
            if cid in seen:
                raise RowError("duplicate", f"{where}: a second box for ({aid}, {generator}); line {seen[cid]} has one")
            seen[cid] = line
            if cid in existing and (not replace or not existing[cid].startswith(f"{IMPORT_STAGE}-")):
                raise RowError("exists", f"{where}: ({aid}, {generator}) was imported before "
                               f"({existing[cid]}); pass --replace to replace it")
            c, d, R = parse_box(row, where)
            obj = lk.objects[aid]
            if "K" in row:
                K_src = _array(row, "K", (3, 3), where)
                if K_src[0, 0] <= 0 or K_src[1, 1] <= 0:
                    raise RowError("bad_value", f"{where}: K has no positive focal lengths: {K_src.tolist()}")
                K_dst = _original_K(lk, obj["image_id"])
                if K_dst is None:
                    raise RowError("no_geometry", f"{where}: K given but image {obj['image_id']} has no geometry row "
                                   "yet (run the geometry stage first)")
                if not np.allclose(K_src, K_dst, rtol=1e-4, atol=1e-3):
                    c, d, R = rebase_boxes_intrinsics(c, d, R, K_src, K_dst)
            score = row.get("score")
            diag = {"imported": 1.0}
            if score is not None:
                if not isinstance(score, int | float) or not math.isfinite(score):
                    raise RowError("bad_value", f"{where}: score {score!r} is not a finite number")
                diag["import_score"] = float(score)
            dims, Rc = canonicalize(d, R)
            n_pts, occ = lk.points.get(aid, (0, 0.0))
            new_rows.setdefault(int(obj["shard"]), []).append(RawCandidateRow(
                candidate_id=cid, annotation_id=aid, image_id=obj["image_id"], shard=int(obj["shard"]),
                generator=generator, step="raw", center_cam=[float(x) for x in c], dimensions=[float(x) for x in dims],
                R_cam=[[float(x) for x in r] for r in Rc], n_points=n_pts, occlusion_ratio=occ, method="import",
                diagnostics=diag))
            if cid in existing:
                replaced_in.setdefault(existing[cid], set()).add(cid)
        except RowError as e:
            fail(line, e)
    for part, cids in replaced_in.items():
        old = pq.read_table(ws.table_dir("candidates_raw") / part)
        keep = old.filter(pc.invert(pc.is_in(old["candidate_id"], pa.array(sorted(cids)))))
        if keep.num_rows:
            ws.write_part("candidates_raw", part, keep)
        else:
            ws.remove_parts("candidates_raw", part)
        rep.replaced += old.num_rows - keep.num_rows
    for shard, rows in sorted(new_rows.items()):
        name = f"{base}-{shard:06d}.parquet"
        ws.write_part("candidates_raw", name, rows_to_table(RawCandidateRow, rows))
        rep.parts.append(name)
        rep.imported += len(rows)
        for r in rows:
            existing[r.candidate_id] = name
    if errors:
        ws.write_part("errors", f"{base}.parquet", rows_to_table(ErrorRow, errors))
        rep.errors += len(errors)
        for e in errors:
            rep.error_kinds[e.kind] = rep.error_kinds.get(e.kind, 0) + 1
