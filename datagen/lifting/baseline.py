"""Generator ``tight_pca_baseline`` (evaluation-only): the honest reference beside the real generators.

Every valid depth pixel inside the 2D box (on a regular stride so at most ``max_points``), lifted
to the camera frame (x right, y down, z forward, m); DBSCAN (eps 0.1 m, min_samples 8, fixed) and
its largest cluster; PCA of the horizontal coordinates for the yaw (gravity-aligned frame when
gravity is given, else the camera frame, i.e. camera y taken as down); the tight min/max box of
the cluster in that frame. No mask, no background removal, no floor: that is the point.
Deterministic (no random choice).
"""

from __future__ import annotations

import numpy as np

from datagen.geometry.camera import backproject_depth
from datagen.geometry.gravity import gravity_aligned_frame
from datagen.lifting.config import BaselineConfig
from datagen.lifting.object_points import _crop_bounds
from datagen.lifting.ransac_pca import FitResult, footprint_box

__all__ = ["fit_tight_pca_baseline"]


def fit_tight_pca_baseline(
    depth_m: np.ndarray,
    K: np.ndarray,
    box_xyxy: np.ndarray,
    cfg: BaselineConfig,
    gravity: np.ndarray | None = None,
) -> FitResult:
    """Tight PCA box of the largest DBSCAN cluster of the points in a 2D box.

    depth_m (H, W) m (0 = none), K (3, 3) px, box_xyxy (4,) px at that resolution, gravity (3,)
    down in the camera frame or None (camera y). Returns a canonicalized FitResult; diagnostics
    n_points (in the box, after the stride) and cluster_share. Raises ValueError("too few points")
    with fewer than cfg.min_points points.
    """
    depth = np.asarray(depth_m)
    x0, y0, x1, y1 = _crop_bounds(box_xyxy, depth.shape)
    if x1 <= x0 or y1 <= y0:
        raise ValueError("too few points: empty box")
    D = depth[y0:y1, x0:x1]
    Kc = np.array(K, dtype=np.float64, copy=True)
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    stride = max(1, int(np.ceil(np.sqrt(D.size / cfg.max_points))))
    P, _ = backproject_depth(D, Kc, stride=stride)
    if P.shape[0] < cfg.min_points:
        raise ValueError(f"too few points: {P.shape[0]} in the box < {cfg.min_points}")
    from sklearn.cluster import DBSCAN  # here, not at import: every stage's worker imports this module

    labels = DBSCAN(eps=cfg.dbscan_eps_m, min_samples=cfg.dbscan_min_samples).fit_predict(P)
    if np.any(labels >= 0):
        Q = P[labels == np.argmax(np.bincount(labels[labels >= 0]))]
    else:
        Q = P
    g = np.array([0.0, 1.0, 0.0]) if gravity is None else np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    Rw = gravity_aligned_frame(g)
    Qw = Q @ Rw.T
    xz = Qw[:, [0, 2]]
    if xz.shape[0] >= 2:
        _, evecs = np.linalg.eigh(np.cov((xz - xz.mean(0)).T) + 1e-12 * np.eye(2))
        theta = float(np.arctan2(evecs[1, 1], evecs[0, 1]))
    else:
        theta = 0.0
    c, s = np.cos(theta), np.sin(theta)
    u = xz[:, 0] * c + xz[:, 1] * s
    v = -xz[:, 0] * s + xz[:, 1] * c
    lo = np.array([u.min(), v.min()])
    hi = np.array([u.max(), v.max()])
    eps_dim = 1e-3  # a single point or a flat set still gives a proper box
    hi = np.maximum(hi, lo + eps_dim)
    y_top, y_bot = float(Qw[:, 1].min()), float(max(Qw[:, 1].max(), Qw[:, 1].min() + eps_dim))
    center, dims, R = footprint_box(Rw, g, theta, lo, hi, y_top, y_bot)
    return FitResult(center, dims, R, {"n_points": float(P.shape[0]), "cluster_share": Q.shape[0] / P.shape[0]})
