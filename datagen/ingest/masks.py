"""COCO segmentations (polygons, uncompressed RLE, compressed RLE) → one compressed RLE counts
string at the image size, with the validity checks pycocotools itself does not make."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils


class MaskError(ValueError):
    """A segmentation that cannot be a mask of its image (the message says why)."""


def decode_counts_string(counts: str | bytes) -> np.ndarray:
    """Run lengths of a COCO compressed RLE string (the inverse of pycocotools' rleToString).

    Vectorised: each run is a little-endian group of 5-bit digits (char - 48, bit 0x20 = more
    digits follow, bit 0x10 of the last digit = sign), and runs after the second are stored as
    differences to the run two before.
    """
    raw = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    a = np.frombuffer(raw, dtype=np.uint8).astype(np.int64) - 48
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    if (a < 0).any() or (a > 63).any():
        raise MaskError("RLE counts string holds characters outside the COCO alphabet")
    more = (a & 0x20) != 0
    if more[-1]:
        raise MaskError("RLE counts string ends inside a number")
    ends = np.flatnonzero(~more)
    starts = np.concatenate(([0], ends[:-1] + 1))
    group = np.repeat(np.arange(ends.size), ends - starts + 1)
    digit_pos = np.arange(a.size) - starts[group]
    if digit_pos.max() > 7:
        raise MaskError("RLE counts string holds a number too large for any image")
    values = np.zeros(ends.size, dtype=np.int64)
    np.add.at(values, group, (a & 0x1F) << (5 * digit_pos))
    ndig = ends - starts + 1
    negative = (a[ends] & 0x10) != 0
    values[negative] -= np.left_shift(1, 5 * ndig[negative])
    # runs 3, 5, 7... add the run two before (cumulatively), likewise 4, 6, 8...
    out = values.copy()
    if out.size > 3:
        out[3::2] = np.cumsum(values[3::2]) + values[1]
    if out.size > 4:
        out[4::2] = np.cumsum(values[4::2]) + values[2]
    return out


def _check_runs(runs: np.ndarray, h: int, w: int) -> None:
    if (runs < 0).any():
        raise MaskError("RLE has negative run lengths")
    total = int(runs.sum())
    if total != h * w:
        raise MaskError(f"RLE run lengths sum to {total}, not height*width = {h}*{w} = {h * w}")


def _check_size(seg: dict, h: int, w: int) -> None:
    size = seg.get("size")
    if not isinstance(size, list) or len(size) != 2:
        raise MaskError(f"RLE 'size' is {size!r}, expected [height, width]")
    if [int(size[0]), int(size[1])] != [h, w]:
        raise MaskError(f"RLE size {size} differs from the image size [{h}, {w}] (height, width)")


def _polygons(seg: list) -> list[list[float]]:
    polys = seg if seg and isinstance(seg[0], list) else [seg]
    for i, p in enumerate(polys):
        if not isinstance(p, list) or len(p) < 6 or len(p) % 2:
            n = len(p) if isinstance(p, list) else type(p).__name__
            raise MaskError(f"polygon {i} has {n} coordinates, needs an even number >= 6")
        # sum() is a C loop: it rejects non-numbers, and any NaN or inf survives into the total.
        try:
            finite = math.isfinite(sum(p))
        except TypeError:
            finite = False
        if not finite:
            raise MaskError(f"polygon {i} holds a non-numeric or non-finite coordinate")
    return polys


def segmentation_to_rle(seg: Any, h: int, w: int) -> str | None:
    """Compressed RLE counts (str) of a COCO segmentation at image size (h, w); None for none.

    Polygons are rasterised with pycocotools (frPyObjects) and merged into one mask; uncompressed
    RLE is compressed; compressed RLE is checked and kept as is. Raises MaskError when invalid.
    """
    if seg is None or (isinstance(seg, list) and not seg):
        return None
    if isinstance(seg, list):
        rles = mask_utils.frPyObjects(_polygons(seg), h, w)
        rle = mask_utils.merge(rles) if len(rles) > 1 else rles[0]
        return rle["counts"].decode("ascii")
    if isinstance(seg, dict):
        counts = seg.get("counts")
        _check_size(seg, h, w)
        if isinstance(counts, list):
            if not all(isinstance(c, int) and not isinstance(c, bool) for c in counts):
                raise MaskError("uncompressed RLE counts must be integers")
            _check_runs(np.asarray(counts, dtype=np.int64), h, w)
            rle = mask_utils.frPyObjects({"counts": counts, "size": [h, w]}, h, w)
            return rle["counts"].decode("ascii")
        if isinstance(counts, str | bytes):
            _check_runs(decode_counts_string(counts), h, w)
            return counts.decode("ascii") if isinstance(counts, bytes) else counts
        raise MaskError(f"RLE counts is a {type(counts).__name__}, expected a list or a string")
    raise MaskError(f"segmentation is a {type(seg).__name__}, expected polygons (list) or RLE (object)")


def decode_mask(counts: str, h: int, w: int) -> np.ndarray:
    """Boolean (h, w) mask of a stored compressed RLE counts string."""
    return mask_utils.decode({"counts": counts.encode("ascii"), "size": [h, w]}).astype(bool)
