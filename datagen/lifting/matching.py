"""Predictions matched to annotations by 2D IoU: one prediction per annotation, Hungarian on IoU.

Used by the 3D-MOOD adapter (its detections are open-vocabulary, not prompted by our boxes) and by
``datagen candidates import`` for rows that name an image and a 2D box instead of an annotation.
Boxes are XYXY px in one image's pixels.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from datagen.geometry.iou import iou_2d_matrix

__all__ = ["match_by_iou"]


def match_by_iou(pred_xyxy: np.ndarray, gt_xyxy: np.ndarray, min_iou: float,
                 allowed: np.ndarray | None = None) -> list[tuple[int, int, float]]:
    """The assignment of predictions (P, 4) to annotations (G, 4) that maximises the summed IoU among
    pairs with IoU >= ``min_iou`` (and ``allowed`` (P, G) bool, e.g. the same category): a list of
    (prediction index, annotation index, IoU), each index at most once, by prediction index."""
    P = np.asarray(pred_xyxy, dtype=np.float64).reshape(-1, 4)
    G = np.asarray(gt_xyxy, dtype=np.float64).reshape(-1, 4)
    if P.shape[0] == 0 or G.shape[0] == 0:
        return []
    iou = iou_2d_matrix(P, G)
    ok = iou >= min_iou
    if allowed is not None:
        ok &= np.asarray(allowed, dtype=bool)
    if not ok.any():
        return []
    # Disallowed pairs cost more than any allowed one, so they are only taken when nothing else is
    # left, and then dropped below.
    cost = np.where(ok, -iou, 1.0)
    rows, cols = linear_sum_assignment(cost)
    return sorted((int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols, strict=True) if ok[r, c])
