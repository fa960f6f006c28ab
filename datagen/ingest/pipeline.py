"""The format-independent parts of an ingest: the category pass, the image pass (file checks in a
thread pool, staged in parts) and the annotation buffer (boxes checked with numpy per flush)."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from datagen.ingest.categories import SourceCategory, Vocabulary
from datagen.ingest.images import ImageRecord
from datagen.ingest.jsonstream import NONFINITE_STRINGS, JsonStream
from datagen.ingest.masks import MaskError, segmentation_to_rle
from datagen.ingest.report import IngestFormatError
from datagen.ingest.transaction import GT_BOX_TYPE, STAGED_ANNOTATIONS, STAGED_IMAGES, Transaction

BOX_SLACK_PX = 1.0
CHECK_CHUNK = 32


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def nonfinite_in(values: Any) -> list[str]:
    """The NaN / Infinity / -Infinity among ``values`` (as floats or as the strings JsonStream reads them as)."""
    if not isinstance(values, list | tuple):
        return []
    out = []
    for v in values:
        if isinstance(v, str) and v in NONFINITE_STRINGS:
            out.append(v)
        elif isinstance(v, float) and not math.isfinite(v):
            out.append("NaN" if math.isnan(v) else ("Infinity" if v > 0 else "-Infinity"))
    return out


def show_values(values: Any) -> str:
    """A box as the file wrote it: NaN and Infinity bare, other strings quoted."""
    if not isinstance(values, list | tuple):
        return repr(values)
    return "[" + ", ".join(v if isinstance(v, str) and v in NONFINITE_STRINGS else repr(v) for v in values) + "]"


def read_categories(
    stream: JsonStream, txn: Transaction, vocab: Vocabulary
) -> tuple[dict[str, str], list[tuple[str, SourceCategory]]]:
    """Map the file's categories onto the vocabulary: (source id → category_id, new source rows)."""
    source = txn.source
    catmap: dict[str, str] = {}
    new: list[tuple[str, SourceCategory]] = []
    first_of: dict[str, tuple[str, str]] = {}  # category_id -> the file's first (id, name) mapped to it
    seen = 0
    for i, rec in enumerate(stream.items("categories.item")):
        seen += 1
        if type(rec) is not dict:
            raise stream.not_an_object("categories", i, rec)
        cid, name = rec.get("id"), rec.get("name")
        if cid is None or not isinstance(name, str) or not name.strip():
            key = f"{source}:category:{cid if cid is not None else f'[{i}]'}"
            txn.error(
                key,
                "malformed_category",
                f"category {cid if cid is not None else f'[{i}]'}: needs id and name",
            )
            continue
        scid = str(cid)
        if scid in catmap:
            txn.error(
                f"{source}:category:{scid}",
                "duplicate_category_id",
                f"category {scid} listed twice; kept the first",
            )
            continue
        syns = rec.get("synonyms")
        freq = rec.get("frequency")
        cat = SourceCategory(
            source_category_id=scid,
            source_name=name,
            synonyms=[s for s in syns if isinstance(s, str)] if isinstance(syns, list) else [],
            frequency=freq if isinstance(freq, str) else None,
        )
        category_id, is_new = vocab.resolve(source, cat)
        catmap[scid] = category_id
        if category_id in first_of:
            other_id, other_name = first_of[category_id]
            txn.warnings.append(
                f"{stream.path}: categories {other_id} ({other_name!r}) and {scid} ({name!r}) have one name "
                f"(or synonym): both map to category {category_id!r}, so their annotations are merged"
            )
        else:
            first_of[category_id] = (scid, name)
        if is_new:
            new.append((category_id, cat))
    if not catmap:
        what = "no 'categories' array" if seen == 0 else f"none of the {seen} categories has an id and a name"
        raise IngestFormatError(f"{stream.path}: {what}; not a {stream.expected} file")
    return catmap, new


def map_category_ids(ids: Any, catmap: dict[str, str]) -> list[str]:
    """Source category ids (LVIS not_exhaustive / neg lists) → our ids; unknown ids are dropped."""
    if not isinstance(ids, list):
        return []
    out = {catmap[str(c)] for c in ids if str(c) in catmap}
    return sorted(out)


@dataclass
class ImageIndex:
    """What the annotation pass needs to know about the file's images."""

    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    skipped: set[str] = field(default_factory=set)
    records: int = 0


def _stage_images(txn: Transaction, recs: list[ImageRecord]) -> None:
    cols: dict[str, list] = {name: [getattr(r, name) for r in recs] for name in STAGED_IMAGES.names}
    txn.stage("images", pa.table(cols, schema=STAGED_IMAGES))


def stage_images(
    txn: Transaction,
    records: Iterable[ImageRecord],
    check: Callable[[ImageRecord], ImageRecord],
    threads: int,
) -> ImageIndex:
    """Check every image record (``check`` runs in a thread pool: file I/O and decoding release
    the GIL) and stage the good ones; duplicate ids keep their first record."""
    index = ImageIndex()
    seen: set[str] = set()
    good: list[ImageRecord] = []
    prefix = txn.source + ":"

    def take(done: list[ImageRecord]) -> None:
        for rec in done:
            if rec.error_kind:
                txn.error(prefix + rec.source_image_id, rec.error_kind, rec.error_message or rec.error_kind)
                index.skipped.add(rec.source_image_id)
                continue
            index.sizes[rec.source_image_id] = (rec.width, rec.height)
            good.append(rec)
        if len(good) >= txn.flush_rows:
            _stage_images(txn, good)
            good.clear()

    def run_chunk(chunk: list[ImageRecord]) -> list[ImageRecord]:
        return [check(r) for r in chunk]

    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="ingest-io") as pool:
        pending: deque[Future[list[ImageRecord]]] = deque()
        chunk: list[ImageRecord] = []
        for rec in records:
            index.records += 1
            sid = rec.source_image_id
            if sid in seen:
                txn.error(
                    prefix + sid,
                    "duplicate_image_id",
                    f"image {sid} ({rec.file_name}) appears more than once; later records skipped",
                )
                continue
            seen.add(sid)
            chunk.append(rec)
            if len(chunk) >= CHECK_CHUNK:
                pending.append(pool.submit(run_chunk, chunk))
                chunk = []
                # A bounded window keeps the parser ahead of the checks without queueing the file.
                while len(pending) > threads * 4:
                    take(pending.popleft().result())
        if chunk:
            pending.append(pool.submit(run_chunk, chunk))
        while pending:
            take(pending.popleft().result())
    if good:
        _stage_images(txn, good)
    return index


def iter_dicts(stream: JsonStream, array: str) -> Iterator[tuple[int, dict]]:
    """(index, record) of ``array``'s items; a non-object item means the file is not this format."""
    for i, rec in enumerate(stream.items(f"{array}.item")):
        if type(rec) is not dict:
            raise stream.not_an_object(array, i, rec)
        yield i, rec


class AnnotationBuffer:
    """Buffered annotations; each flush checks the boxes of the whole buffer with numpy (finite,
    positive area, inside the image within BOX_SLACK_PX, then clipped) and stages it.

    The parse loop appends one tuple per annotation to ``rows`` (the cheapest thing Python can do
    per record) in ROW_FIELDS order and calls ``flush`` when ``len(rows) >= limit``; the flush
    transposes the tuples into columns in C.
    """

    ROW_FIELDS = (
        "idx", "annotation_id", "source_annotation_id", "source_image_id", "category_id",
        "box", "area", "iscrowd", "mask_rle", "wh", "gt_box3d",
    )  # fmt: skip

    def __init__(self, txn: Transaction, box_format: str):
        if box_format not in ("xywh", "xyxy"):
            raise ValueError(box_format)
        self.txn = txn
        self.xywh = box_format == "xywh"
        self.added = 0
        self.limit = txn.flush_rows
        self.rows: list[tuple] = []

    def __len__(self) -> int:
        return len(self.rows)

    @staticmethod
    def _box_array(boxes: tuple[list, ...]) -> np.ndarray:
        try:
            b = np.asarray(boxes, dtype=np.float64)
            if b.shape == (len(boxes), 4):
                return b
        except (TypeError, ValueError):
            pass
        # Some box holds a non-number: convert row by row, NaN marks the bad ones.
        out = np.full((len(boxes), 4), np.nan)
        for i, box in enumerate(boxes):
            if all(_is_number(v) for v in box):
                out[i] = box
        return out

    def flush(self) -> None:
        n = len(self.rows)
        if not n:
            return
        idx, ids, source_ids, image_ids, cats, boxes, areas_in, crowd, masks, wh_in, gt = zip(
            *self.rows, strict=True
        )
        self.rows.clear()  # in place: the parse loop holds a bound rows.append
        b = self._box_array(boxes)
        wh = np.asarray(wh_in, dtype=np.float64).reshape(n, 2)
        x1, y1 = b[:, 0], b[:, 1]
        x2, y2 = (x1 + b[:, 2], y1 + b[:, 3]) if self.xywh else (b[:, 2], b[:, 3])
        W, H = wh[:, 0], wh[:, 1]
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(b).all(axis=1)
            empty = finite & ((x2 <= x1) | (y2 <= y1))
            outside = (
                finite
                & ~empty
                & (
                    (x1 < -BOX_SLACK_PX)
                    | (y1 < -BOX_SLACK_PX)
                    | (x2 > W + BOX_SLACK_PX)
                    | (y2 > H + BOX_SLACK_PX)
                )
            )
            cx1, cy1 = np.clip(x1, 0, W), np.clip(y1, 0, H)
            cx2, cy2 = np.clip(x2, 0, W), np.clip(y2, 0, H)
            # A box lying wholly inside the slack margin has no area left once clipped.
            empty |= finite & ~outside & ((cx2 <= cx1) | (cy2 <= cy1))
        bad = ~finite | empty | outside
        fmt = "[x, y, w, h]" if self.xywh else "[x1, y1, x2, y2]"
        for i in np.flatnonzero(bad):
            what = f"annotation {source_ids[i]} (image {image_ids[i]}): bbox {fmt} = {show_values(boxes[i])}"
            if not finite[i]:
                odd = nonfinite_in(boxes[i])
                kind = "invalid_bbox"
                why = (f"holds {', '.join(dict.fromkeys(odd))} (not a finite number)" if odd
                       else "holds a non-numeric or non-finite value")
            elif empty[i]:
                kind, why = "zero_area_bbox", "has zero area"
            else:
                kind = "bbox_outside_image"
                why = f"extends more than {BOX_SLACK_PX:g} px outside the {int(W[i])}x{int(H[i])} image"
            self.txn.error(ids[i], kind, f"{what} {why}")
        keep = ~bad
        xyxy = np.stack([cx1, cy1, cx2, cy2], axis=1)[keep]
        if self.xywh:
            # COCO [x, y, w, h] is in pixel-corner coordinates (pixel i spans [i, i + 1)); ours put pixel
            # centres at integers (ARCHITECTURE.md), so the box moves by half a pixel.
            xyxy -= 0.5
        nan = math.nan
        areas = np.asarray([a if _is_number(a) else nan for a in areas_in], dtype=np.float64)[keep]
        box_area = (xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])
        areas = np.where(np.isnan(areas), box_area, areas)
        sel = pa.array(keep)
        table = pa.table(
            {
                "idx": pa.array(idx, pa.int64()).filter(sel),
                "annotation_id": pa.array(ids, pa.string()).filter(sel),
                "source_annotation_id": pa.array(source_ids, pa.string()).filter(sel),
                "source_image_id": pa.array(image_ids, pa.string()).filter(sel),
                "category_id": pa.array(cats, pa.string()).filter(sel),
                "bbox_xyxy": pa.FixedSizeListArray.from_arrays(pa.array(xyxy.ravel()), 4),
                "area": pa.array(areas),
                "iscrowd": pa.array(crowd, pa.bool_()).filter(sel),
                "mask_rle": pa.array(masks, pa.string()).filter(sel),
                "gt_box3d": pa.array(gt, GT_BOX_TYPE).filter(sel),
            }
        )
        self.txn.stage("annotations", table.cast(STAGED_ANNOTATIONS))
        self.added += int(keep.sum())


def image_and_category(rec: dict, key: str, aid: str, sid: str, sizes: dict, skipped: set, catmap: dict[str, str],
                       error) -> tuple[tuple[int, int], str] | None:
    """The (width, height) of an annotation's image and its vocabulary category, or None after recording
    why not (its image was skipped, is not in the file, or its category id is unknown)."""
    wh = sizes.get(sid)
    if wh is None:
        if sid in skipped:
            error(key, "image_skipped", f"annotation {aid} skipped because its image {sid} was skipped")
        else:
            error(key, "unknown_image", f"annotation {aid}: image id {sid} is not among the file's images")
        return None
    cat = catmap.get(str(rec.get("category_id")))
    if cat is None:
        error(key, "unknown_category", f"annotation {aid} (image {sid}): unknown category id {rec.get('category_id')}")
        return None
    return wh, cat


@dataclass(frozen=True)
class AnnotationFormat:
    """What sets one format's annotation records apart; :func:`stream_annotations` does the rest.

    box_format: the buffer's "xywh" | "xyxy". needs / needs_all: what a record must hold, in the
    per-record message and in the whole-file one. has_box_key(rec): False marks the record
    malformed before any lookup. box(rec) -> (raw 2D box or None, the invalid_bbox message when
    None, whether that record also counts as malformed). area(rec) (None: the box's) and
    gt_box3d(rec) (None: no 3D box).
    """

    box_format: str
    needs: str
    needs_all: str
    box: Callable[[dict], tuple[Any, str | None, bool]]
    has_box_key: Callable[[dict], bool] = lambda rec: True
    area: Callable[[dict], Any] = lambda rec: None
    gt_box3d: Callable[[dict], Any] = lambda rec: None


def stream_annotations(
    stream: JsonStream, txn: Transaction, index: ImageIndex, catmap: dict[str, str], no_masks: bool,
    fmt: AnnotationFormat,
) -> None:
    """Stream a file's annotations into the buffer. Per-record work is only what needs the record
    itself (lookups, the mask conversion); the box checks run per flush in numpy. Raises
    IngestFormatError when every record is malformed (the file is not this format)."""
    buf = AnnotationBuffer(txn, fmt.box_format)
    rows, limit = buf.rows, buf.limit
    append = rows.append
    sizes, skipped = index.sizes, index.skipped
    prefix = txn.source + ":"
    error = txn.error
    seen = malformed = 0
    for i, rec in iter_dicts(stream, "annotations"):
        seen += 1
        aid, sid = rec.get("id"), rec.get("image_id")
        if aid is None or sid is None or not fmt.has_box_key(rec):
            malformed += 1
            label = aid if aid is not None else f"[{i}]"
            error(f"{prefix}{label}", "malformed_annotation", f"annotation {label}: needs {fmt.needs}")
            continue
        aid, sid = str(aid), str(sid)
        key = prefix + aid
        found = image_and_category(rec, key, aid, sid, sizes, skipped, catmap, error)
        if found is None:
            continue
        wh, cat = found
        box, problem, box_malformed = fmt.box(rec)
        if box is None:
            malformed += box_malformed
            error(key, "invalid_bbox", f"annotation {aid} (image {sid}): {problem}")
            continue
        rle = None
        seg = None if no_masks else rec.get("segmentation")
        if seg:
            try:
                rle = segmentation_to_rle(seg, wh[1], wh[0])
            except (MaskError, TypeError, ValueError) as e:
                error(key, "invalid_mask", f"annotation {aid} (image {sid}): invalid segmentation: {e}")
                continue
        append((i, key, aid, sid, cat, box, fmt.area(rec), bool(rec.get("iscrowd")), rle, wh, fmt.gt_box3d(rec)))
        if len(rows) >= limit:
            buf.flush()
    buf.flush()
    txn.records_seen["annotations"] = seen
    if seen and malformed == seen:
        raise IngestFormatError(
            f"{stream.path}: none of the {seen} annotations has {fmt.needs_all}; not a {stream.expected} file"
        )
