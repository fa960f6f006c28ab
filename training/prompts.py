"""Geometric prompts for promptable 3D detection training: jittered box prompts and point prompts.

WildDet3D (after SAM3) trains with text, box, point and exemplar prompts sampled jointly; a box or
point prompt is a "single-target geometric query ... directly assigned to one selected instance".
This module samples those prompts from ground truth. Everything is numpy and driven by an explicit
``numpy.random.Generator`` so that a Dataset item is a pure function of (seed, epoch, image id,
category id), whatever the DataLoader worker or process that builds it.

Conventions (ARCHITECTURE.md): pixel (col i, row j) has its centre at (i, j); boxes are XYXY px;
points are (u, v) = (column, row) px; an image of (w, h) px is clipped to ``[0, w-1] x [0, h-1]``.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils

__all__ = [
    "decode_segmentation",
    "jitter_boxes",
    "prompt_rng",
    "sample_points",
    "sample_points_in_box",
    "sample_points_in_mask",
]


def prompt_rng(seed: int, image_id: int, category_id: int, epoch: int = 0) -> np.random.Generator:
    """The generator for one (image, category) prompt entry.

    Ids may be negative or huge; they are reduced mod 2**63 because SeedSequence wants
    non-negative entropy, and different tuples still give independent streams.
    """
    entropy = [int(x) % (1 << 63) for x in (seed, epoch, image_id, category_id)]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def jitter_boxes(
    boxes_xyxy: np.ndarray,
    rng: np.random.Generator,
    image_size: tuple[int, int] | None = None,
    noise_frac: float = 0.1,
    max_noise_px: float = 20.0,
) -> np.ndarray:
    """Noisy copies of 2D boxes, as box prompts.

    boxes_xyxy (N, 4) px; image_size (w, h) px or None. Each coordinate moves by Gaussian noise
    with std ``noise_frac`` times the box side along that axis, capped at ``max_noise_px`` (the
    SAM recipe: 10 % of the side, at most 20 px), so small boxes stay on their object. The result
    is re-sorted so x1 <= x2, y1 <= y2, and clipped to ``[0, w-1] x [0, h-1]`` when a size is given.
    Non-finite input boxes stay NaN. Returns (N, 4) float64 px.
    """
    b = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    side = np.concatenate([b[:, 2:] - b[:, :2]] * 2, axis=1)
    std = np.minimum(noise_frac * np.abs(side), max_noise_px)
    # Draw for every row, even invalid ones, so one bad box does not shift the others' noise.
    noise = rng.standard_normal(b.shape) * np.nan_to_num(std)
    out = b + noise
    lo = np.minimum(out[:, :2], out[:, 2:])
    hi = np.maximum(out[:, :2], out[:, 2:])
    out = np.concatenate([lo, hi], axis=1)
    if image_size is not None:
        w, h = image_size
        out = np.clip(out, 0.0, np.array([w - 1.0, h - 1.0, w - 1.0, h - 1.0]))
    out[~np.all(np.isfinite(b), axis=1)] = np.nan
    return out


def decode_segmentation(segmentation: Any, height: int, width: int) -> np.ndarray | None:
    """A COCO segmentation (RLE dict with str/bytes or list counts, or polygon list) -> (h, w) bool.

    ``height`` and ``width`` are used for polygons and uncompressed RLE; a compressed RLE carries
    its own ``size`` = [h, w], which may differ from the image's (the caller rescales). Returns None
    for a missing or empty-string segmentation.
    """
    if segmentation is None or segmentation == [] or segmentation == {}:
        return None
    if isinstance(segmentation, dict):
        counts = segmentation.get("counts")
        if isinstance(counts, list):
            h, w = segmentation.get("size", [height, width])
            rle = mask_utils.frPyObjects(segmentation, int(h), int(w))
        else:
            rle = dict(segmentation)
            if isinstance(counts, str):
                rle["counts"] = counts.encode("ascii")
    else:
        rles = mask_utils.frPyObjects(segmentation, int(height), int(width))
        rle = mask_utils.merge(rles)
    with warnings.catch_warnings():
        # pycocotools' decode trips numpy 2's __array__(copy=...) deprecation; the result is unaffected.
        warnings.simplefilter("ignore", DeprecationWarning)
        return mask_utils.decode(rle).astype(bool)


def sample_points_in_mask(
    mask: np.ndarray, num_points: int, rng: np.random.Generator, image_size: tuple[int, int] | None = None
) -> np.ndarray:
    """``num_points`` pixel centres drawn uniformly (with replacement) from a mask's True pixels.

    mask (h_m, w_m) bool; image_size (w, h) of the image the points are for, when it differs from
    the mask's (points are mapped by the pixel-centre rule x' = (x + 0.5) * s - 0.5).
    Returns (num_points, 2) float64 (u, v) px, or NaN rows when the mask is empty.
    """
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return np.full((num_points, 2), np.nan)
    pick = rng.integers(0, rows.size, size=num_points)
    pts = np.stack([cols[pick], rows[pick]], axis=-1).astype(np.float64)
    if image_size is not None and (image_size[0], image_size[1]) != (mask.shape[1], mask.shape[0]):
        s = np.array([image_size[0] / mask.shape[1], image_size[1] / mask.shape[0]])
        pts = (pts + 0.5) * s - 0.5
    return pts


def sample_points_in_box(box_xyxy: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """``num_points`` points uniform in an XYXY box (4,) px -> (num_points, 2) (u, v) px; NaN if invalid."""
    b = np.asarray(box_xyxy, dtype=np.float64)
    u = rng.uniform(size=(num_points, 2))
    if not (np.all(np.isfinite(b)) and b[2] >= b[0] and b[3] >= b[1]):
        return np.full((num_points, 2), np.nan)
    return b[:2] + u * (b[2:] - b[:2])


def sample_points(
    segmentations: Sequence[Any],
    boxes_xyxy: np.ndarray,
    image_size: tuple[int, int],
    num_points: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Positive point prompts for each instance: inside its mask when it has one, else its box.

    segmentations: N COCO segmentations or None; boxes_xyxy (N, 4) px; image_size (w, h) px.
    Returns points (N, num_points, 2) float64 (u, v) px and labels (N, num_points) int64:
    1 = positive point, -1 = no point (neither a usable mask nor a valid box; the point is NaN).
    """
    w, h = image_size
    n = len(segmentations)
    points = np.full((n, num_points, 2), np.nan)
    for i, seg in enumerate(segmentations):
        mask = decode_segmentation(seg, h, w) if seg is not None else None
        if mask is not None and mask.any():
            points[i] = sample_points_in_mask(mask, num_points, rng, image_size)
        else:
            points[i] = sample_points_in_box(boxes_xyxy[i], num_points, rng)
    labels = np.where(np.all(np.isfinite(points), axis=-1), 1, -1).astype(np.int64)
    return points, labels
