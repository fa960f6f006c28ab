"""Ingest of COCO-format annotation files as COCO, LVIS, Objects365 and V3Det publish them.

The file is streamed in three passes (categories, images, annotations; COCO puts categories last,
and the annotations need both). Memory is bounded by one flush of rows, whatever the file size.
"""

from __future__ import annotations

import posixpath
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from datagen.config import Config
from datagen.console import bytes_progress
from datagen.ingest.categories import Vocabulary, category_rows
from datagen.ingest.images import VERIFY_MODES, ImageRecord, check_image_file, outside_root, path_in_root
from datagen.ingest.jsonstream import JsonStream
from datagen.ingest.pipeline import (
    AnnotationFormat,
    iter_dicts,
    map_category_ids,
    read_categories,
    stage_images,
    stream_annotations,
)
from datagen.ingest.report import IngestFormatError, IngestReport, RssMonitor
from datagen.ingest.transaction import CommitResult, Transaction
from datagen.store import Workspace
from schemas import check_source_name


def _check_args(ws: Workspace, source: str, config: Config | None) -> Config:
    check_source_name(source)
    config = config if config is not None else ws.config()
    verify = config["ingest"].verify_images
    if verify not in VERIFY_MODES:
        raise ValueError(f"ingest.verify_images = {verify!r}; expected one of {', '.join(VERIFY_MODES)}")
    return config


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _coco_images(
    stream: JsonStream, txn: Transaction, images_dir: Path, catmap: dict[str, str], counts: dict[str, int]
):
    """ImageRecords of the file's images; records without id, file name and size become errors."""
    root = str(images_dir)
    for i, rec in iter_dicts(stream, "images"):
        counts["seen"] += 1
        sid, w, h = rec.get("id"), rec.get("width"), rec.get("height")
        file_name, alt = rec.get("file_name"), None
        url = rec.get("coco_url")
        if not file_name and isinstance(url, str) and url:
            # LVIS v1 lists images by URL only: .../train2017/000000391895.jpg
            parts = urlparse(url).path.rsplit("/", 2)
            file_name = parts[-1]
            if len(parts) >= 2:
                alt = path_in_root(root, posixpath.join(parts[-2], parts[-1]))
        if sid is None or not isinstance(file_name, str) or not file_name or not (_is_int(w) and _is_int(h)):
            counts["malformed"] += 1
            label = sid if sid is not None else f"[{i}]"
            txn.error(
                f"{txn.source}:{label}",
                "malformed_image",
                f"image {label}: needs id, file_name (or coco_url), integer width and height; "
                f"got keys {sorted(rec)}",
            )
            continue
        path = path_in_root(root, file_name)
        image = ImageRecord(
            idx=i,
            source_image_id=str(sid),
            file_name=file_name,
            file_path=path or "",
            width=w,
            height=h,
            not_exhaustive_category_ids=map_category_ids(rec.get("not_exhaustive_category_ids"), catmap),
            neg_category_ids=map_category_ids(rec.get("neg_category_ids"), catmap),
            alt_path=alt,
        )
        yield image if path is not None else outside_root(image, "file_name", root)


def _coco_box(rec: dict) -> tuple[Any, str | None, bool]:
    bbox = rec.get("bbox")
    if type(bbox) is not list or len(bbox) != 4:
        return None, f"bbox {bbox!r} is not [x, y, w, h]", bbox is None
    return bbox, None, False


COCO_ANNOTATIONS = AnnotationFormat(
    box_format="xywh", needs="id and image_id", needs_all="id, image_id and bbox", box=_coco_box,
    area=lambda rec: rec.get("area"),
)


def make_report(txn: Transaction, result: CommitResult, mon: RssMonitor) -> IngestReport:
    return IngestReport(
        batch=txn.batch if result.committed else None,
        source=txn.source,
        file=txn.file,
        images_added=result.images_added,
        image_sources_added=result.image_sources_added,
        annotations_added=result.annotations_added,
        annotations_linked=result.annotations_linked,
        categories_added=result.categories_added,
        rows_skipped=result.rows_skipped,
        errors=result.errors,
        images_in_file=txn.records_seen["images"],
        annotations_in_file=txn.records_seen["annotations"],
        images_resolved=result.images_resolved,
        annotations_resolved=result.annotations_resolved,
        warnings=list(txn.warnings),
    )


def check_images_seen(stream: JsonStream, counts: dict[str, int], needs: str) -> None:
    if counts["seen"] == 0:
        raise IngestFormatError(
            f"{stream.path}: no 'images' array (or it is empty); not a {stream.expected} file"
        )
    if counts["malformed"] == counts["seen"]:
        raise IngestFormatError(
            f"{stream.path}: none of the {counts['seen']} images has {needs}; not a {stream.expected} file"
        )


def ingest_coco(
    ws: Workspace,
    ann_path: Path,
    images_dir: Path,
    source: str,
    split: str = "train",
    no_masks: bool = False,
    config: Config | None = None,
    progress: bool = False,
) -> IngestReport:
    """Ingest one COCO-format annotation file (COCO, LVIS, Objects365, V3Det, or any other) as one transaction.

    ``source`` is any valid source name (``schemas.check_source_name``; ids are ``<source>:<id>``).

    Images are matched to the workspace by file identity, categories to the shared vocabulary, and
    annotations linked to the same object of earlier sources. Bad rows become ``errors`` rows and are
    skipped; a file that is not valid COCO-format JSON raises IngestFormatError and writes nothing.
    ``no_masks`` drops segmentations. ``progress`` shows each pass over the file as a bar (on stderr).
    """
    config = _check_args(ws, source, config)
    ann_path, images_dir = Path(ann_path).resolve(), Path(images_dir).resolve()
    icfg = config["ingest"]
    with RssMonitor() as mon, bytes_progress(progress) as bar:
        stream = JsonStream(ann_path, "COCO-format", progress=bar if progress else None)
        with Transaction(ws, config, "coco", source, ann_path, split) as txn:
            vocab = Vocabulary.load(ws)
            catmap, new_cats = read_categories(stream, txn, vocab)
            counts = {"seen": 0, "malformed": 0}
            index = stage_images(
                txn,
                _coco_images(stream, txn, images_dir, catmap, counts),
                lambda r: check_image_file(r, icfg.verify_images),
                int(icfg.io_threads),
            )
            txn.records_seen["images"] = counts["seen"]
            check_images_seen(stream, counts, "id, file_name (or coco_url), width and height")
            stream_annotations(stream, txn, index, catmap, no_masks, COCO_ANNOTATIONS)
            commit_task = bar.add_task("commit (dedupe, link, write)", total=None, bytes=False)
            result = txn.commit(category_rows(source, txn.batch, new_cats))
            bar.update(commit_task, total=1, completed=1)
            report = make_report(txn, result, mon)
    report.seconds, report.peak_rss_mb = mon.seconds, mon.peak_mb
    return report
