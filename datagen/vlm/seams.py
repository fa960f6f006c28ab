"""The composite filter's CPU pre-check: long straight seams spanning the image.

A collage, a grid or two photos side by side join sub-images along straight lines that run across
the whole image, parallel to its sides: on one side of the line the pixels belong to one photo, on
the other side to another, so nearly every row (for a vertical seam) changes abruptly there. A single
photograph seldom has an edge that is exactly axis-aligned, one pixel sharp and unbroken from border
to border.

``seam_strength(rgb)`` measures, for every interior column (row) boundary, the share of rows
(columns) whose colour step across it is large both in absolute terms and against the steps on
either side (so a textured region does not count); the strongest boundary's share is the image's
seam strength in [0, 1]. A strength >= ``composite.seam_composite_min`` answers "composite"
without a call; one below ``composite.seam_single_max`` (0 = never by default) answers "single".
docs/vlm.md has the measurement on collages built from ``synth`` images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STEP_MIN = 12.0  # grey levels (0-255): a seam step must be at least this
CONTRAST = 2.0  # and this many times the larger of the neighbouring steps (1 px either side)
BORDER = 0.04  # boundaries within this share of the image's edges are ignored (frames, letterboxing)


@dataclass(frozen=True)
class Seam:
    """The strongest straight seam: its axis ("vertical" = a column boundary), position (px from the
    left / top edge, the boundary between pixel pos-1 and pos) and strength (share of the line)."""

    axis: str
    position: int
    strength: float


def _boundary_share(g: np.ndarray) -> np.ndarray:
    """For each boundary between columns j-1 and j of grey image g (H, W) float: the share of rows
    whose step there is a seam step. Returns (W,) with 0 where not measured."""
    d = np.abs(np.diff(g, axis=1))  # (H, W-1): step between column j and j+1 at index j
    h, w1 = d.shape
    out = np.zeros(w1 + 1)
    if w1 < 3:
        return out
    left = np.pad(d, ((0, 0), (1, 0)))[:, :-1]
    right = np.pad(d, ((0, 0), (0, 1)))[:, 1:]
    sharp = (d >= STEP_MIN) & (d >= CONTRAST * np.maximum(left, right))
    share = sharp.mean(axis=0)
    lo, hi = int(np.ceil(BORDER * (w1 + 1))), int(np.floor((1 - BORDER) * (w1 + 1)))
    out[1:] = share
    out[: max(lo, 1)] = 0.0
    out[hi:] = 0.0
    return out


def strongest_seam(rgb: np.ndarray) -> Seam:
    """The strongest axis-aligned seam of an (H, W, 3) uint8 RGB (or (H, W)) image. Vectorised numpy."""
    img = np.asarray(rgb, dtype=np.float64)
    g = img @ np.array([0.299, 0.587, 0.114]) if img.ndim == 3 else img
    cols = _boundary_share(g)
    rows = _boundary_share(g.T)
    jc, jr = int(np.argmax(cols)), int(np.argmax(rows))
    if cols[jc] >= rows[jr]:
        return Seam("vertical", jc, float(cols[jc]))
    return Seam("horizontal", jr, float(rows[jr]))


def precheck(rgb: np.ndarray, composite_min: float, single_max: float) -> tuple[bool | None, Seam]:
    """(True: composite, False: single image, None: ask the VLM) and the seam it is based on."""
    seam = strongest_seam(rgb)
    if seam.strength >= composite_min:
        return True, seam
    if seam.strength < single_max:
        return False, seam
    return None, seam
