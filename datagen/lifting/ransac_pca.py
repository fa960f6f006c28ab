"""Generator ``ransac_pca``: an upright box from an object's cleaned points.

Frames: input points are in the camera frame (x right, y down, z forward, m). The fit works in
the gravity-aligned frame of :func:`datagen.geometry.gravity_aligned_frame` ("world": y = gravity,
down; x, z horizontal; the camera at the origin), where an upright box is a footprint rectangle
in (x, z) times a vertical interval in y.

1. PCA of the horizontal coordinates gives a first yaw.
2. RANSAC over yaw: each hypothesis is the direction of a random pair of points at least
   ``min_pair_frac`` of the footprint extent apart (mod 90°: a rectangle has two axes), plus the
   PCA yaw. A hypothesis is scored by the rectangle aligned with it that spans the points (between
   the ``extent_quantile`` quantiles): sum over points of max(0, 1 - e / eps), e the distance to
   the nearest rectangle edge, eps = inlier_m + inlier_rel x distance. Points on the visible
   faces lie on edges only at the right yaw, so one face (I-shape) or two (L-shape) suffice and
   the hidden faces need no points. The best is refined on a fine grid of ±refine_deg.
3. A footprint side thinner than ``min_aspect`` of the other (only one face seen, no top) is grown
   away from the camera to that share: the hidden depth is unknown, a flat box is surely wrong.
4. Height: the vertical extent; when the floor plane is given and the bottom is within
   ``floor_snap_m`` of it, the box reaches down to the floor (the bottom rows of an object are
   often cut by erosion, occlusion or the floor's own points being removed).

The result is canonicalized (W <= L, yaw in [0, pi)).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datagen.geometry.boxes import canonicalize
from datagen.geometry.gravity import gravity_aligned_frame, upright_rotation
from datagen.lifting.config import RansacPcaConfig
from datagen.lifting.object_points import ObjectPoints

__all__ = ["FitResult", "fit_ransac_pca", "footprint_box", "rectangle_fit_scores"]


@dataclass
class FitResult:
    """A fitted box in the camera frame: center (3,) m, dimensions (W, H, L) m, R (3, 3) with
    columns the local axes (canonicalized), and scalar diagnostics of the fit."""

    center: np.ndarray
    dimensions: np.ndarray
    R: np.ndarray
    diagnostics: dict[str, float] = field(default_factory=dict)


def _rotate_uv(xz: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal coords (N, 2) = (x, z) -> (u, v) (M, N) in frames turned by theta (M,) rad."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, z = xz[None, :, 0], xz[None, :, 1]
    return x * c + z * s, -x * s + z * c


def _quantile_rows(a: np.ndarray, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Per row of a (M, N): the q and 1 - q order statistics (partition, not a full sort)."""
    n = a.shape[1]
    lo_k = int(np.floor(q * (n - 1)))
    hi_k = int(np.ceil((1.0 - q) * (n - 1)))
    part = np.partition(a, [lo_k, hi_k], axis=1)
    return part[:, lo_k], part[:, hi_k]


def rectangle_fit_scores(xz: np.ndarray, theta: np.ndarray, eps: float, q: float) -> np.ndarray:
    """Edge-closeness score of the rectangle aligned with each yaw hypothesis.

    xz (N, 2) m horizontal coordinates, theta (M,) rad (rectangle u axis = (cos, sin) in (x, z)),
    eps m, q extent quantile -> (M,) scores: sum over points of max(0, 1 - e / eps), e the
    distance to the nearest edge of the rectangle spanning the [q, 1 - q] quantiles.
    """
    u, v = _rotate_uv(xz, theta)
    ulo, uhi = _quantile_rows(u, q)
    vlo, vhi = _quantile_rows(v, q)
    e = np.minimum(
        np.minimum(np.abs(u - ulo[:, None]), np.abs(uhi[:, None] - u)),
        np.minimum(np.abs(v - vlo[:, None]), np.abs(vhi[:, None] - v)),
    )
    return np.clip(1.0 - e / eps, 0.0, None).sum(axis=1)


def footprint_box(
    Rw: np.ndarray, gravity: np.ndarray, theta: float, uv_lo: np.ndarray, uv_hi: np.ndarray, y_top: float,
    y_bot: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upright box from a footprint rectangle in the gravity-aligned frame.

    Rw (3, 3) world_from_cam, gravity (3,), theta rad (rectangle u axis = (cos, sin) in world
    (x, z)), uv_lo / uv_hi (2,) m rectangle bounds along (u, v), y_top < y_bot m along gravity.
    Returns canonicalized (center_cam (3,) m, dimensions (W, H, L) m, R_cam (3, 3)).
    """
    uc, vc = 0.5 * (uv_lo + uv_hi)
    c, s = np.cos(theta), np.sin(theta)
    center_w = np.array([uc * c - vc * s, 0.5 * (y_top + y_bot), uc * s + vc * c])
    # Local x (spans L) is the u axis: rot_y(yaw) sends x to (cos yaw, 0, -sin yaw), so yaw = -theta.
    L, W = uv_hi - uv_lo
    dims = np.array([W, y_bot - y_top, L])
    R = upright_rotation(gravity, -theta)
    dims, R = canonicalize(dims, R)
    return Rw.T @ center_w, dims, R


def fit_ransac_pca(
    obj: ObjectPoints,
    gravity: np.ndarray,
    cfg: RansacPcaConfig,
    rng: np.random.Generator,
    floor: tuple[np.ndarray, float] | None = None,
) -> FitResult:
    """Fit an upright box (local y = gravity) to an object's cleaned points.

    obj.points (N, 3) m camera frame; gravity (3,) down in the camera frame; floor optional
    (normal_down (3,), offset m), the plane normal_down . x = offset in the camera frame.
    Diagnostics: inlier_share (points within eps of an edge), n_visible_faces (footprint edges
    holding >= face_min_share of the edge inliers), floor_contact (1 when the bottom was snapped
    to the floor), grown_thin_side (1 when the hidden depth was set by min_aspect),
    yaw_minus_pca_deg, n_fit_points.
    """
    g = np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    P = np.asarray(obj.points, dtype=np.float64)
    if P.shape[0] < 3:
        raise ValueError(f"too few points: {P.shape[0]} for ransac_pca")
    if P.shape[0] > cfg.max_points:
        P = P[rng.choice(P.shape[0], cfg.max_points, replace=False)]
    Rw = gravity_aligned_frame(g)
    Pw = P @ Rw.T
    xz = Pw[:, [0, 2]]
    n = xz.shape[0]

    mu = xz.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((xz - mu).T) + 1e-12 * np.eye(2))
    major = evecs[:, 1]
    theta_pca = float(np.arctan2(major[1], major[0]) % (np.pi / 2))
    extent = 2.0 * np.sqrt(3.0 * max(evals[1], 1e-12))  # full width of a uniform spread

    # Draw extra pairs so that enough survive the minimum-separation test.
    i = rng.integers(0, n, size=4 * cfg.n_hypotheses)
    j = rng.integers(0, n, size=4 * cfg.n_hypotheses)
    d = xz[j] - xz[i]
    ok = np.hypot(d[:, 0], d[:, 1]) >= cfg.min_pair_frac * extent
    d = d[ok][: cfg.n_hypotheses]
    thetas = np.concatenate([[theta_pca], np.arctan2(d[:, 1], d[:, 0]) % (np.pi / 2)])

    dist = float(np.median(np.linalg.norm(P, axis=1)))
    eps = cfg.inlier_m + cfg.inlier_rel * dist
    q = cfg.extent_quantile
    scores = rectangle_fit_scores(xz, thetas, eps, q)
    best = float(thetas[int(np.argmax(scores))])
    fine = best + np.deg2rad(np.linspace(-cfg.refine_deg, cfg.refine_deg, cfg.refine_steps))
    fscores = rectangle_fit_scores(xz, fine, eps, q)
    theta = float(fine[int(np.argmax(fscores))])

    u, v = _rotate_uv(xz, np.array([theta]))
    u, v = u[0], v[0]
    lo = np.array([np.quantile(u, q), np.quantile(v, q)])
    hi = np.array([np.quantile(u, 1 - q), np.quantile(v, 1 - q)])
    ed = np.stack([np.abs(u - lo[0]), np.abs(hi[0] - u), np.abs(v - lo[1]), np.abs(hi[1] - v)], 1)
    nearest = np.argmin(ed, axis=1)
    inl = ed[np.arange(n), nearest] < eps
    face_counts = np.bincount(nearest[inl], minlength=4)
    n_faces = int(np.sum(face_counts >= cfg.face_min_share * max(inl.sum(), 1)))

    # Grow a too-thin side away from the camera (at the world origin, i.e. u = v = 0).
    grown = 0.0
    size = hi - lo
    thin = int(np.argmin(size))
    need = cfg.min_aspect * size[1 - thin]
    if size[thin] < need:
        grown = 1.0
        extra = need - size[thin]
        if lo[thin] > 0:
            hi[thin] += extra
        elif hi[thin] < 0:
            lo[thin] -= extra
        else:
            lo[thin] -= 0.5 * extra
            hi[thin] += 0.5 * extra
    for k in range(2):
        if hi[k] - lo[k] < cfg.min_dim_m:
            mid = 0.5 * (hi[k] + lo[k])
            lo[k], hi[k] = mid - 0.5 * cfg.min_dim_m, mid + 0.5 * cfg.min_dim_m

    y = Pw[:, 1]
    y_top, y_bot = float(np.quantile(y, q)), float(np.quantile(y, 1 - q))
    contact = 0.0
    if floor is not None:
        n_w = Rw @ np.asarray(floor[0], dtype=np.float64)
        uc, vc = 0.5 * (lo + hi)
        c, s = np.cos(theta), np.sin(theta)
        xc, zc = uc * c - vc * s, uc * s + vc * c
        if abs(n_w[1]) > 1e-6:
            y_floor = (float(floor[1]) - n_w[0] * xc - n_w[2] * zc) / n_w[1]
            if abs(y_floor - y_bot) <= cfg.floor_snap_m and y_floor > y_top:
                y_bot, contact = y_floor, 1.0
    if y_bot - y_top < cfg.min_dim_m:
        mid = 0.5 * (y_bot + y_top)
        y_top, y_bot = mid - 0.5 * cfg.min_dim_m, mid + 0.5 * cfg.min_dim_m

    center, dims, R = footprint_box(Rw, g, theta, lo, hi, y_top, y_bot)
    dyaw = (theta - theta_pca + np.pi / 4) % (np.pi / 2) - np.pi / 4
    diag = {
        "inlier_share": float(inl.mean()),
        "n_visible_faces": float(n_faces),
        "floor_contact": contact,
        "grown_thin_side": grown,
        "yaw_minus_pca_deg": float(np.rad2deg(dyaw)),
        "n_fit_points": float(n),
    }
    return FitResult(center=center, dimensions=dims, R=R, diagnostics=diag)
