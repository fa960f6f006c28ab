"""Sub-score labels of candidates from their error against a ground-truth box, by fixed bins.

The six criteria of the paper's VLM scorer, each from one error measure (boxes in the camera frame,
metres, (W, H, L) with R_cam; both boxes canonicalised first, :func:`datagen.geometry.boxes.canonicalize`):

==============  ==========================================================  ==========  ==========
criterion       error                                                        2 (good)    1 (fair)
==============  ==========================================================  ==========  ==========
scale           ``|log(cbrt(V) / cbrt(V_gt))|`` (overall size)              <= 0.15     <= 0.35
translation     ``|c - c_gt| / z_gt`` (centre error relative to GT depth)   <= 0.05     <= 0.12
shape           max over axes of ``|log(d_i / d_gt,i) - mean_j log(...)|``  <= 0.15     <= 0.35
rotation        yaw error in degrees (mod 180; mod 90 when the GT footprint  <= 10       <= 25
                is nearly square, W / L >= 0.9)
tilt            angle between the box's up axis (local y) and the GT's, deg  <= 5        <= 15
category        1 when the box is of the annotation's category, else 0      (0 | 1)
==============  ==========================================================  ==========  ==========

Anything beyond the "fair" bound is 0. The total is category + the five sub-scores (0..11), the
range the paper's selection threshold (> 10) is set on. The same bins label the geometric scorer's
training rows (:mod:`datagen.scoring.model`) and the perturbed boxes of ``datagen vlm make-sft``, so
a perturbation's size sets its label (:func:`error_for_label` gives an error inside a bin).
"""

from __future__ import annotations

import numpy as np

from datagen.geometry.boxes import canonicalize, yaw_of

CRITERIA = ("category", "scale", "translation", "shape", "rotation", "tilt")
GRADED = CRITERIA[1:]  # the 0..2 criteria
# criterion -> (bound of 2, bound of 1), in the error's unit (table above).
BINS: dict[str, tuple[float, float]] = {
    "scale": (0.15, 0.35),
    "translation": (0.05, 0.12),
    "shape": (0.15, 0.35),
    "rotation": (10.0, 25.0),
    "tilt": (5.0, 15.0),
}
SQUARE_FOOTPRINT = 0.9  # GT W / L at or above this: yaw is compared modulo 90 degrees
TOTAL_MAX = 11


def box_errors(center: np.ndarray, dims: np.ndarray, R: np.ndarray, gt_center: np.ndarray, gt_dims: np.ndarray,
               gt_R: np.ndarray) -> dict[str, np.ndarray]:
    """Per box, the error of each graded criterion (units of :data:`BINS`).

    center (n, 3), dims (n, 3) = (W, H, L), R (n, 3, 3) and the same for the GT -> name -> (n,).
    """
    cd, cR = canonicalize(np.asarray(dims, np.float64), np.asarray(R, np.float64))
    gd, gR = canonicalize(np.asarray(gt_dims, np.float64), np.asarray(gt_R, np.float64))
    cd = np.maximum(cd, 1e-6)
    gd = np.maximum(gd, 1e-6)
    logr = np.log(cd) - np.log(gd)
    mean = logr.mean(axis=1)
    depth = np.maximum(np.abs(np.asarray(gt_center, np.float64)[:, 2]), 1e-6)
    dyaw = np.abs(yaw_of(cR) - yaw_of(gR)) % np.pi
    yaw = np.degrees(np.minimum(dyaw, np.pi - dyaw))
    square = gd[:, 0] / gd[:, 2] >= SQUARE_FOOTPRINT
    yaw = np.where(square, np.minimum(yaw, 90.0 - yaw), yaw)
    up = np.abs(np.sum(cR[:, :, 1] * gR[:, :, 1], axis=1))
    return {
        "scale": np.abs(mean),
        "translation": np.linalg.norm(np.asarray(center, np.float64) - np.asarray(gt_center, np.float64),
                                      axis=1) / depth,
        "shape": np.max(np.abs(logr - mean[:, None]), axis=1),
        "rotation": yaw,
        "tilt": np.degrees(np.arccos(np.clip(up, 0.0, 1.0))),
    }


def label_of(criterion: str, error: np.ndarray) -> np.ndarray:
    """Errors (n,) of one graded criterion -> labels (n,) int 0..2 by :data:`BINS`."""
    good, fair = BINS[criterion]
    e = np.asarray(error, dtype=np.float64)
    return np.where(e <= good, 2, np.where(e <= fair, 1, 0)).astype(np.int64)


def labels_from_errors(errors: dict[str, np.ndarray], category: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """All six labels and ``total``: graded ones by :func:`label_of`, category given (default 1)."""
    n = len(next(iter(errors.values())))
    out = {"category": np.ones(n, np.int64) if category is None else np.asarray(category, np.int64)}
    for c in GRADED:
        out[c] = label_of(c, errors[c])
    out["total"] = sum(out[c] for c in CRITERIA)
    return out


def error_for_label(criterion: str, label: int, u: float) -> float:
    """An error magnitude of ``criterion`` that falls in bin ``label``, at position ``u`` in [0, 1) of
    the bin (kept away from the bounds so rounding never moves it). The 0 bin spans (fair, 2.5 x fair]."""
    good, fair = BINS[criterion]
    lo, hi = {2: (0.0, good), 1: (good, fair), 0: (fair, 2.5 * fair)}[int(label)]
    margin = 0.1 * (hi - lo)
    return lo + margin + (hi - lo - 2 * margin) * float(u)


def total_bin(total: np.ndarray) -> np.ndarray:
    """The paper's validation bins of the total: '<7', '7', '8', '9', '10', '11'."""
    t = np.asarray(total)
    return np.where(t < 7, "<7", t.astype(str))
