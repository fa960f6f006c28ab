"""Ingest of Omni3D-format files: images with intrinsics (and our ``gravity_cam`` extension),
annotations with ground-truth 3D boxes, and optional sensor depth maps found by image file stem.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from datagen.config import Config
from datagen.console import bytes_progress
from datagen.ingest.categories import Vocabulary, category_rows
from datagen.ingest.coco import _check_args, _is_int, check_images_seen, make_report
from datagen.ingest.depth_files import (
    DepthError,
    check_depth,
    configured_max_depth_m,
    depth_scale_of,
    find_depth,
)
from datagen.ingest.images import ImageRecord, check_image_file, outside_root, path_in_root
from datagen.ingest.jsonstream import JsonStream
from datagen.ingest.pipeline import (
    AnnotationFormat,
    iter_dicts,
    nonfinite_in,
    read_categories,
    show_values,
    stage_images,
    stream_annotations,
)
from datagen.ingest.report import IngestReport, RssMonitor
from datagen.ingest.transaction import Transaction
from datagen.store import Workspace

BOX_KEYS = ("bbox2D_tight", "bbox2D_trunc", "bbox2D_proj")


def _finite_numbers(v: Any, n: int) -> bool:
    return (
        isinstance(v, list)
        and len(v) == n
        and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    )


def _matrix3(v: Any) -> list[list[float]] | None:
    if isinstance(v, list) and len(v) == 3 and all(_finite_numbers(r, 3) for r in v):
        return [[float(x) for x in r] for r in v]
    return None


def _intrinsics(K: Any) -> tuple[list[list[float]] | None, str | None]:
    if K is None:
        return None, None
    m = _matrix3(K)
    if m is None:
        return None, f"K {K!r} is not a 3x3 matrix of finite numbers"
    if m[0][0] <= 0 or m[1][1] <= 0:
        return None, f"K has non-positive focal lengths fx={m[0][0]}, fy={m[1][1]}"
    return m, None


def _gravity(g: Any) -> tuple[list[float] | None, str | None]:
    if g is None:
        return None, None
    if not _finite_numbers(g, 3):
        return None, f"gravity_cam {g!r} is not a 3-vector of finite numbers"
    n = math.sqrt(sum(x * x for x in g))
    if n == 0:
        return None, "gravity_cam is the zero vector"
    return [x / n for x in g], None


def _omni_images(stream: JsonStream, txn: Transaction, images_dir: Path, counts: dict[str, int]):
    root = str(images_dir)
    for i, rec in iter_dicts(stream, "images"):
        counts["seen"] += 1
        sid, w, h, rel = rec.get("id"), rec.get("width"), rec.get("height"), rec.get("file_path")
        label = sid if sid is not None else f"[{i}]"
        if sid is None or not isinstance(rel, str) or not rel or not (_is_int(w) and _is_int(h)):
            counts["malformed"] += 1
            txn.error(
                f"{txn.source}:{label}",
                "malformed_image",
                f"image {label}: needs id, file_path, integer width and height; got keys {sorted(rec)}",
            )
            continue
        K, k_err = _intrinsics(rec.get("K"))
        g, g_err = _gravity(rec.get("gravity_cam"))
        if k_err or g_err:
            # Failed here, reported by the image pass with the others (and its annotations skipped).
            kind = "invalid_K" if k_err else "invalid_gravity"
            bad = ImageRecord(idx=i, source_image_id=str(sid), file_name=rel, file_path="", width=w, height=h)
            yield bad.fail(kind, f"image {sid} ({rel}): {k_err or g_err}; skipped")
            continue
        scene = rec.get("scene")
        path = path_in_root(root, rel)
        image = ImageRecord(
            idx=i,
            source_image_id=str(sid),
            file_name=rel,
            file_path=path or "",
            width=w,
            height=h,
            K_px=K,
            gravity_cam=g,
            scene=scene if isinstance(scene, str) else None,
        )
        yield image if path is not None else outside_root(image, "file_path", root)


def _make_check(verify: str, depth_dir: Path | None, depth_scale: float, max_depth_m: float):
    def check(rec: ImageRecord) -> ImageRecord:
        if rec.error_kind:
            return rec
        check_image_file(rec, verify)
        if rec.error_kind or depth_dir is None:
            return rec
        path = find_depth(depth_dir, rec.file_name)
        if path is None:
            return rec
        try:
            scale = (
                depth_scale_of(path, depth_scale)
                if verify == "none"
                else check_depth(path, rec.width, rec.height, depth_scale, max_depth_m)
            )
        except DepthError as e:
            return rec.fail(e.kind, f"image {rec.source_image_id} ({rec.file_name}): {e}; skipped")
        rec.depth_path, rec.depth_scale = str(path), scale
        return rec

    return check


def _gt_box(rec: dict) -> dict | None:
    center, dims, R = rec.get("center_cam"), rec.get("dimensions"), _matrix3(rec.get("R_cam"))
    if not (_finite_numbers(center, 3) and _finite_numbers(dims, 3) and R is not None):
        return None
    vis, trunc = rec.get("visibility"), rec.get("truncation")
    return {
        "center_cam": [float(x) for x in center],
        "dimensions": [float(x) for x in dims],
        "R_cam": R,
        "valid3D": bool(rec.get("valid3D", True)) and not bool(rec.get("behind_camera", False)),
        "visibility": float(vis) if isinstance(vis, int | float) and vis >= 0 else None,
        "truncation": float(trunc) if isinstance(trunc, int | float) and trunc >= 0 else None,
    }


def _box2d(rec: dict) -> list | None:
    """The best known 2D box: tight (from the 2D annotation), else the projected box clipped to
    the image, else the projected box; -1 entries mean unknown."""
    for k in BOX_KEYS:
        b = rec.get(k)
        if _finite_numbers(b, 4) and not all(v == -1 for v in b):
            return b
    return None


def _omni_box(rec: dict) -> tuple[Any, str | None, bool]:
    box = _box2d(rec)
    if box is not None:
        return box, None, False
    odd = [f"{k} = {show_values(rec[k])} holds {', '.join(dict.fromkeys(nonfinite_in(rec[k])))}"
           for k in BOX_KEYS if nonfinite_in(rec.get(k))]
    return None, f"no known 2D box among {', '.join(BOX_KEYS)}" + (f" ({'; '.join(odd)})" if odd else ""), False


OMNI3D_ANNOTATIONS = AnnotationFormat(
    box_format="xyxy", needs="id, image_id and a bbox2D", needs_all="id, image_id and a bbox2D", box=_omni_box,
    has_box_key=lambda rec: any(k in rec for k in BOX_KEYS), gt_box3d=_gt_box,
)


def ingest_omni3d(
    ws: Workspace,
    ann_path: Path,
    images_dir: Path,
    depth_dir: Path | None = None,
    depth_scale: float = 0.001,
    source: str = "omni3d",
    split: str = "train",
    config: Config | None = None,
    no_masks: bool = False,
    progress: bool = False,
) -> IngestReport:
    """Ingest one Omni3D-format file as one transaction: K → ``image_sources.K_px``, ``gravity_cam``,
    3D boxes → ``annotations.gt_box3d``, and the depth map of each image (same relative path or
    same stem under ``depth_dir``; ``.png`` × ``depth_scale``, ``.npz`` mm, ``.npy`` m).
    ``no_masks`` drops segmentations (to run and evaluate the box-only path). ``progress`` shows each
    pass over the file as a bar (on stderr)."""
    config = _check_args(ws, source, config)
    ann_path, images_dir = Path(ann_path).resolve(), Path(images_dir).resolve()
    depth_dir = Path(depth_dir).resolve() if depth_dir is not None else None
    icfg = config["ingest"]
    with RssMonitor() as mon, bytes_progress(progress) as bar:
        stream = JsonStream(ann_path, "Omni3D-format", progress=bar if progress else None)
        with Transaction(ws, config, "omni3d", source, ann_path, split) as txn:
            vocab = Vocabulary.load(ws)
            catmap, new_cats = read_categories(stream, txn, vocab)
            counts = {"seen": 0, "malformed": 0}
            index = stage_images(
                txn,
                _omni_images(stream, txn, images_dir, counts),
                _make_check(icfg.verify_images, depth_dir, float(depth_scale), configured_max_depth_m(config)),
                int(icfg.io_threads),
            )
            txn.records_seen["images"] = counts["seen"]
            check_images_seen(stream, counts, "id, file_path, width and height")
            stream_annotations(stream, txn, index, catmap, no_masks, OMNI3D_ANNOTATIONS)
            commit_task = bar.add_task("commit (dedupe, link, write)", total=None, bytes=False)
            result = txn.commit(category_rows(source, txn.batch, new_cats))
            bar.update(commit_task, total=1, completed=1)
            report = make_report(txn, result, mon)
    report.seconds, report.peak_rss_mb = mon.seconds, mon.peak_mb
    return report
