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
2b. Round objects (ours): a RANSAC circle (circumcircles of point triplets, Gauss-Newton refined)
   is fitted to the same coordinates. When it explains them ``round_score_ratio`` better than the
   rectangle (both scored with an eps no larger than ``round_eps_rel`` of the footprint), its
   inliers cover ``round_min_span_deg`` of arc, its centre lies beyond the arc from the camera and
   the cylinder would not look wider than the 2D box, the footprint is the circle's 2r x 2r square:
   a can or a lamp shade shows only its near half, which no rectangle edge completes.
2c. Boundary compensation (ours): the outermost points lie ``obj.boundary_px`` inside the object's
   outline (the mask's erosion radius, the box path's dropped edge cells); the footprint grows by
   that many pixels' worth of metres at the points' median depth on every side, the top rises by
   as much.
3. Height: the vertical extent; when the floor plane is given and the bottom is within
   ``floor_snap_m`` of it, the box reaches down to the floor (the bottom rows of an object are
   often cut by erosion, occlusion or the floor's own points being removed).
4. The 2D box as a constraint (ours; when ``obj`` carries its view: box, K, image size): the far
   footprint side along each axis the camera is outside of, and the bottom (not below the floor),
   are hidden or often lost (a one-face view's depth, thin legs, a lamp's pole, the far edge of a
   top seen at a grazing angle), so the points only bound them from inside. They grow by the least
   amounts that make the projected box (clipped to the image) fill the 2D box: the summed gap of
   the four edges beyond ``frustum_tol_px``, relative to the box's size, plus ``frustum_reg`` per
   box extent of growth, minimised over a joint grid of the three growths and then per growth.
   Growth never pushes the projection past the 2D box, so occluded objects stay conservative,
   and with the category's size prior a grown extent stops at its longest maximum (issue 21: a
   bed whose far side is lost, its headboard filling the 2D box's top, ran on to 3-5.7 m).
5. A footprint side thinner than ``min_aspect`` of the other (only one face seen, no top) is grown
   away from the camera to that share (the hidden depth is unknown, a flat box is surely wrong),
   unless the 2D box bounds that side (growing it further would overshoot the box).

The result is canonicalized (W <= L, yaw in [0, pi)).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datagen.geometry.boxes import canonicalize
from datagen.geometry.camera import corners_to_xyxy
from datagen.geometry.gravity import gravity_aligned_frame, upright_rotation
from datagen.lifting.config import RansacPcaConfig
from datagen.lifting.object_points import ObjectPoints

__all__ = [
    "FitResult", "fit_footprint_circle", "fit_ransac_pca", "footprint_box", "gravity_frame_points",
    "rectangle_fit_scores",
]


@dataclass
class FitResult:
    """A fitted box in the camera frame: center (3,) m, dimensions (W, H, L) m, R (3, 3) with
    columns the local axes (canonicalized), and scalar diagnostics of the fit."""

    center: np.ndarray
    dimensions: np.ndarray
    R: np.ndarray
    diagnostics: dict[str, float] = field(default_factory=dict)


def gravity_frame_points(
    obj: ObjectPoints, gravity: np.ndarray, max_points: int, rng: np.random.Generator, generator: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An upright fitter's inputs: the object's points, subsampled, in the gravity-aligned frame.

    gravity (3,) down in the camera frame (any length); at most max_points points are kept (a
    random subset). Returns (unit gravity (3,), points P (N, 3) m camera frame, Rw (3, 3)
    world_from_cam, Pw = P in the gravity-aligned frame (N, 3) m). Raises ValueError("too few
    points: ...") below 3 points, naming the generator.
    """
    g = np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    P = np.asarray(obj.points, dtype=np.float64)
    if P.shape[0] < 3:
        raise ValueError(f"too few points: {P.shape[0]} for {generator}")
    if P.shape[0] > max_points:
        P = P[rng.choice(P.shape[0], max_points, replace=False)]
    Rw = gravity_aligned_frame(g)
    return g, P, Rw, P @ Rw.T


def _rotate_uv(xz: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal coords (N, 2) = (x, z) -> (u, v) (M, N) in frames turned by theta (M,) rad."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, z = xz[None, :, 0], xz[None, :, 1]
    u = x * c
    u += z * s
    v = z * c
    v -= x * s  # = -x s + z c exactly
    return u, v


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
    # In place on (M, N) buffers: with ~100 hypotheses x 1024 points, fresh temporaries (and their
    # page faults) cost as much as the arithmetic.
    e = np.abs(u - ulo[:, None])
    np.minimum(e, np.abs(np.subtract(uhi[:, None], u, out=u), out=u), out=e)
    np.minimum(e, np.abs(np.subtract(v, vlo[:, None], out=u), out=u), out=e)
    np.minimum(e, np.abs(np.subtract(vhi[:, None], v, out=v), out=v), out=e)
    return _soft_inlier_score(e, eps, overwrite=True)


def _soft_inlier_score(e: np.ndarray, eps: float, overwrite: bool = False) -> np.ndarray:
    """Sum over the last axis of max(0, 1 - e / eps): distances e m to a model (rectangle edges or
    circle) scored so that both models are compared on the same scale. overwrite: e may be used
    as the work buffer."""
    w = np.divide(e, eps, out=e if overwrite else None)
    np.subtract(1.0, w, out=w)
    return np.maximum(w, 0.0, out=w).sum(axis=-1)


def fit_footprint_circle(
    xz: np.ndarray, eps: float, rng: np.random.Generator, n_hypotheses: int, max_radius: float
) -> tuple[np.ndarray, float, float, float] | None:
    """RANSAC circle through the horizontal coordinates of a round object's visible surface.

    xz (N, 2) m; eps m the inlier band; hypotheses are the circumcircles of random point triplets
    with radius <= max_radius m, scored like rectangles (sum over points of max(0, 1 - e / eps),
    e = | |p - c| - r |); the best is refined by Gauss-Newton on the geometric residuals of its
    inliers. Returns (centre (2,) m, radius m, score, angular span of the inliers in degrees) or
    None when no triplet gives a circle.
    """
    n = xz.shape[0]
    if n < 5:
        return None
    idx = rng.integers(0, n, size=(3, 2 * n_hypotheses))
    a, b, c = xz[idx[0]], xz[idx[1]], xz[idx[2]]
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-12
    a, b, c, d = a[ok], b[ok], c[ok], d[ok]
    na, nb, nc = (a * a).sum(1), (b * b).sum(1), (c * c).sum(1)
    cen = np.stack([na * (b[:, 1] - c[:, 1]) + nb * (c[:, 1] - a[:, 1]) + nc * (a[:, 1] - b[:, 1]),
                    na * (c[:, 0] - b[:, 0]) + nb * (a[:, 0] - c[:, 0]) + nc * (b[:, 0] - a[:, 0])], 1) / d[:, None]
    r = np.linalg.norm(a - cen, axis=1)
    keep = r <= max_radius
    cen, r = cen[keep][:n_hypotheses], r[keep][:n_hypotheses]
    if r.size == 0:
        return None
    dx, dz = xz[None, :, 0] - cen[:, 0, None], xz[None, :, 1] - cen[:, 1, None]  # (M, N) each
    res = np.abs(np.sqrt(dx * dx + dz * dz) - r[:, None])
    scores = _soft_inlier_score(res, eps)
    k = int(np.argmax(scores))
    c0, r0 = cen[k].copy(), float(r[k])
    inl = res[k] < eps
    for _ in range(5):  # Gauss-Newton on e_i = |p_i - c| - r over the inliers
        dv = xz[inl] - c0
        dist = np.maximum(np.linalg.norm(dv, axis=1), 1e-12)
        J = np.column_stack([-dv / dist[:, None], -np.ones(dist.size)])
        step, *_ = np.linalg.lstsq(J, -(dist - r0), rcond=None)
        c0, r0 = c0 + step[:2], r0 + float(step[2])
    if not (np.all(np.isfinite(c0)) and 0.0 < r0 <= max_radius):
        c0, r0 = cen[k].copy(), float(r[k])
    e = np.abs(np.linalg.norm(xz - c0, axis=1) - r0)
    score = float(_soft_inlier_score(e, eps))
    ang = np.sort(np.arctan2(*(xz[e < eps] - c0).T[::-1]))
    if ang.size < 2:
        return c0, r0, score, 0.0
    gaps = np.diff(np.r_[ang, ang[0] + 2.0 * np.pi])
    return c0, r0, score, float(np.degrees(2.0 * np.pi - gaps.max()))


def _circle_fits_2d_box(
    Rw: np.ndarray, center_xz: np.ndarray, radius: float, y: float, obj: ObjectPoints, cfg: RansacPcaConfig
) -> bool:
    """Whether a vertical cylinder of that radius would look no wider than the object's 2D box.

    Background points on an arc-like spread (box-only clouds) can fit a large circle; its
    silhouette (the circle at height y, gravity-aligned frame, projected and clipped to the image)
    must not be wider than ``round_max_width_ratio`` times the 2D box plus ``frustum_tol_px``.
    True when the view (box, K, image size) is unknown.
    """
    if obj.box_xyxy is None or obj.K is None or obj.image_size is None:
        return True
    a = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    ring = np.column_stack([center_xz[0] + radius * np.cos(a), np.full(a.size, y), center_xz[1] + radius * np.sin(a)])
    xyxy = corners_to_xyxy(ring @ Rw, obj.K, 0.05)  # world -> camera: row-vector form of Rw.T x_w
    if not np.all(np.isfinite(xyxy)):
        return False
    u0, u1 = max(float(xyxy[0]), 0.0), min(float(xyxy[2]), obj.image_size[0] - 1.0)
    b = np.asarray(obj.box_xyxy, dtype=np.float64)
    bw = min(b[2], obj.image_size[0] - 1.0) - max(b[0], 0.0)
    return (u1 - u0) <= cfg.round_max_width_ratio * bw + cfg.frustum_tol_px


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


def _projected_extents(
    Rw: np.ndarray, theta: float, lo: np.ndarray, hi: np.ndarray, y_top: np.ndarray, y_bot: np.ndarray,
    K: np.ndarray, near: float,
) -> np.ndarray:
    """2D boxes (G, 4) px of G upright boxes sharing a yaw, NaN where a corner is behind ``near``.

    lo, hi (G, 2) footprint bounds along (u, v) m; y_top, y_bot (G,) m; gravity-aligned frame.
    """
    c, s = np.cos(theta), np.sin(theta)
    u = np.stack([lo[:, 0], hi[:, 0]], 1)[:, :, None, None]  # (G, 2, 1, 1)
    v = np.stack([lo[:, 1], hi[:, 1]], 1)[:, None, :, None]  # (G, 1, 2, 1)
    y = np.stack([y_top, y_bot], 1)[:, None, None, :]  # (G, 1, 1, 2)
    shape = (lo.shape[0], 2, 2, 2)
    Xw = np.stack([np.broadcast_to(u * c - v * s, shape), np.broadcast_to(y, shape),
                   np.broadcast_to(u * s + v * c, shape)], -1).reshape(-1, 8, 3)
    return corners_to_xyxy(Xw @ Rw, K, near)  # world -> camera: x_cam = Rw.T x_w, row-vector form x_w @ Rw


def _frustum_growth(
    Rw: np.ndarray, theta: float, lo: np.ndarray, hi: np.ndarray, y_top: float, y_bot: float,
    y_floor: float | None, box_xyxy: np.ndarray, K: np.ndarray, image_size: tuple[int, int], cfg: RansacPcaConfig,
    grow_axes: np.ndarray | None = None, max_extent_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, float, float, np.ndarray]:
    """Grow the hidden sides of a fitted box until its projection fills the 2D box.

    The far footprint side along each axis whose slab the camera (u = v = 0) is outside of, and
    the bottom (never below ``y_floor``), are hidden or often lost (thin legs, a pole, the far
    edge of a top seen at a grazing angle): the points only bound them from inside. They grow by
    the least amounts (e_u, e_v, e_bottom) >= 0 that minimise the summed gap between the
    projected box (clipped to the image) and the 2D box, each edge's gap taken beyond
    ``frustum_tol_px`` and divided by the box's width or height. A joint grid over the three,
    then coordinate refinement. ``max_extent_m``: no grown footprint extent passes it (the
    category prior's). Returns (lo, hi, y_bot, edge loss before - after) and an array
    with, per footprint axis, 1 where the 2D box bounds that side (growing it to the limit would
    add edge loss), else 0.
    """
    W, H = image_size
    rect = np.array([0.0, 0.0, W - 1.0, H - 1.0])
    b = np.asarray(box_xyxy, dtype=np.float64)
    b = np.concatenate([np.maximum(b[:2], rect[:2]), np.minimum(b[2:], rect[2:])])
    scale = np.maximum(np.array([b[2] - b[0], b[3] - b[1]] * 2), 1.0)
    size = hi - lo
    ref = max(float(size.max()), y_bot - y_top, cfg.min_dim_m)
    # Sign of growth per footprint axis: +1 grows hi, -1 grows lo, 0 (camera inside the slab) none.
    sgn = np.where(lo > 0, 1.0, np.where(hi < 0, -1.0, 0.0))
    if grow_axes is not None:
        sgn = sgn * np.asarray(grow_axes, dtype=np.float64)
    e_max = np.append(cfg.frustum_max_growth * ref * np.abs(sgn), 0.0)
    if max_extent_m is not None:
        e_max[:2] = np.minimum(e_max[:2], np.maximum(max_extent_m - size, 0.0))
    if y_floor is not None:
        e_max[2] = max(0.0, y_floor - y_bot)
    else:
        e_max[2] = cfg.frustum_max_growth * ref
    near = 0.05

    def edge_loss(E: np.ndarray) -> np.ndarray:
        lo_g = np.where(sgn < 0, lo - E[:, :2], lo)
        hi_g = np.where(sgn > 0, hi + E[:, :2], hi)
        p = _projected_extents(Rw, theta, lo_g, hi_g, np.full(E.shape[0], y_top), y_bot + E[:, 2], K, near)
        p = np.concatenate([np.maximum(p[:, :2], rect[:2]), np.minimum(p[:, 2:], rect[2:])], 1)
        gap = np.maximum(np.abs(p - b) - cfg.frustum_tol_px, 0.0) / scale
        return np.where(np.all(np.isfinite(p), 1), gap.sum(1), np.inf)

    n = cfg.frustum_steps
    t = np.linspace(0.0, 1.0, n) ** 2
    ticks = [t * e for e in e_max]
    E = np.stack(np.meshgrid(*ticks, indexing="ij"), -1).reshape(-1, 3)
    reg = cfg.frustum_reg * (E / ref).sum(1)
    L = edge_loss(E)
    l0 = float(L[0])  # the grid's first row is no growth
    if not np.isfinite(l0) or not np.any(np.isfinite(L)):
        return lo, hi, y_bot, 0.0, np.zeros(2)
    k = int(np.argmin(L + reg))
    best = E[k].copy()
    best_l = float(L[k])
    # Coordinate refinement: in each pass every growth is tried on a finer grid around the best
    # (one vectorised call), and the best single move is taken.
    axes = np.flatnonzero(e_max > 0)
    offs = np.linspace(-1.0, 1.0, n) / (n - 1)
    for _ in range(4 if axes.size else 0):
        cand = np.repeat(best[None], axes.size * n, 0)
        for i, a in enumerate(axes):
            cand[i * n:(i + 1) * n, a] = np.clip(best[a] + offs * e_max[a], 0.0, e_max[a])
        la = edge_loss(cand)
        tot = la + cfg.frustum_reg * (cand / ref).sum(1)
        ka = int(np.argmin(tot))
        if not tot[ka] < best_l + cfg.frustum_reg * (best / ref).sum() - 1e-9:
            break
        best, best_l = cand[ka].copy(), float(la[ka])
    lo_g = np.where(sgn < 0, lo - best[:2], lo)
    hi_g = np.where(sgn > 0, hi + best[:2], hi)
    # Which footprint sides does the box bound? Growing a side to ``min_aspect`` of the other (what
    # step 5 would do) must add edge loss. Probing at the growth limit instead called almost every
    # side bounded (far enough, any box overshoots), which left one-face views as slabs.
    size_g = hi_g - lo_g
    probe = np.maximum(cfg.min_aspect * size_g[::-1] - size_g, 0.0)
    far = np.repeat(best[None], 2, 0)
    far[[0, 1], [0, 1]] += probe
    bounded = ((edge_loss(far) > best_l + 1e-6) & (probe > 0) & (sgn != 0)).astype(np.float64)
    return lo_g, hi_g, y_bot + best[2], l0 - best_l, bounded


def fit_ransac_pca(
    obj: ObjectPoints,
    gravity: np.ndarray,
    cfg: RansacPcaConfig,
    rng: np.random.Generator,
    floor: tuple[np.ndarray, float] | None = None,
    prior: dict | None = None,
) -> FitResult:
    """Fit an upright box (local y = gravity) to an object's cleaned points.

    obj.points (N, 3) m camera frame; gravity (3,) down in the camera frame; floor optional
    (normal_down (3,), offset m), the plane normal_down . x = offset in the camera frame; prior
    optional, the category's size prior (``longest_max`` m caps step 4's footprint growth at
    ``frustum_prior_cap`` times it).
    Diagnostics: inlier_share (points within eps of an edge), n_visible_faces (footprint edges
    holding >= face_min_share of the edge inliers), floor_contact (1 when the bottom reaches the
    floor), grown_thin_side (1 when the hidden depth was set by min_aspect), yaw_minus_pca_deg,
    n_fit_points, frustum_gain (edge loss removed by step 4), frustum_grown_m (largest footprint
    growth of step 4), frustum_bottom_m (how far step 4 moved the bottom down), round (1 when the
    circle's square was taken, step 2b), circle_vs_rectangle (their score ratio),
    boundary_margin_m (step 2c's growth per side).
    """
    g, P, Rw, Pw = gravity_frame_points(obj, gravity, cfg.max_points, rng, "ransac_pca")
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
    # Ranking ~100 hypotheses needs far fewer points than placing the best one: score them on a
    # strided subset (row-major or random order, so it stays spread over the object), refine on all.
    step = max(1, int(np.ceil(n / cfg.score_max_points)))
    scores = rectangle_fit_scores(xz[::step], thetas, eps, q)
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

    y = Pw[:, 1]
    y_top, y_bot = float(np.quantile(y, q)), float(np.quantile(y, 1 - q))
    # A round object (can, cup, pot, lamp shade) shows an arc, which no rectangle edge fits: when a
    # circle explains the footprint clearly better, the footprint is the circle's square.
    is_round, circle_ratio = 0.0, 0.0
    if cfg.round_fit:
        extent_fp = float(np.max(hi - lo))
        eps_c = min(eps, cfg.round_eps_rel * extent_fp)
        circ = fit_footprint_circle(xz, eps_c, rng, cfg.round_hypotheses,
                                    0.5 * cfg.round_max_diameter_ratio * extent_fp)
        if circ is not None:
            cen, rad, c_score, span = circ
            r_score = float(rectangle_fit_scores(xz, np.array([theta]), eps_c, q)[0])
            circle_ratio = c_score / max(r_score, 1e-9)
            # The visible arc is the near side: the centre lies beyond the points from the camera.
            beyond = np.hypot(*cen) > float(np.median(np.hypot(xz[:, 0], xz[:, 1])))
            if (circle_ratio >= cfg.round_score_ratio and span >= cfg.round_min_span_deg and beyond
                    and _circle_fits_2d_box(Rw, cen, rad, 0.5 * (y_top + y_bot), obj, cfg)):
                cu, cv = _rotate_uv(cen[None], np.array([theta]))
                c_uv = np.array([cu[0, 0], cv[0, 0]])
                lo, hi = c_uv - rad, c_uv + rad
                is_round = 1.0

    # The outermost points lie boundary_px inside the object's outline (erosion, dropped edge
    # cells): the extents they span are short by that much on every silhouette side.
    margin = 0.0
    if cfg.boundary_compensation and obj.boundary_px > 0 and obj.K is not None:
        z_med = float(np.median(P[:, 2]))
        margin = float(obj.boundary_px) * z_med / float(obj.K[0, 0])
        lo, hi = lo - margin, hi + margin
        y_top -= float(obj.boundary_px) * z_med / float(obj.K[1, 1])
    contact = 0.0
    y_floor = None
    if floor is not None:
        n_w = Rw @ np.asarray(floor[0], dtype=np.float64)
        uc, vc = 0.5 * (lo + hi)
        c, s = np.cos(theta), np.sin(theta)
        xc, zc = uc * c - vc * s, uc * s + vc * c
        if abs(n_w[1]) > 1e-6:
            y_floor = (float(floor[1]) - n_w[0] * xc - n_w[2] * zc) / n_w[1]
            if abs(y_floor - y_bot) <= cfg.floor_snap_m and y_floor > y_top:
                y_bot, contact = y_floor, 1.0

    # Hidden sides grown until the projection fills the 2D box (when the view is known).
    frustum_gain, bounded = 0.0, np.zeros(2)
    h_before = y_bot - y_top
    size0 = hi - lo
    if cfg.frustum_growth and obj.box_xyxy is not None and obj.K is not None and obj.image_size is not None:
        cap = None
        if prior is not None and cfg.frustum_prior_cap is not None and prior.get("longest_max"):
            cap = float(prior["longest_max"]) * cfg.frustum_prior_cap
        lo, hi, y_bot, frustum_gain, bounded = _frustum_growth(
            Rw, theta, lo, hi, y_top, y_bot, y_floor, obj.box_xyxy, obj.K, obj.image_size, cfg, max_extent_m=cap
        )
        if y_floor is not None and y_floor - y_bot <= 1e-6:
            contact = 1.0
    grown_fp = float(np.abs((hi - lo) - size0).max())
    grown_bottom = float(max(0.0, (y_bot - y_top) - h_before))

    # Grow a too-thin side away from the camera (at the world origin, i.e. u = v = 0), unless the
    # 2D box bounds that side.
    grown = 0.0
    size = hi - lo
    thin = int(np.argmin(size))
    need = cfg.min_aspect * size[1 - thin]
    if size[thin] < need and not bounded[thin]:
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
        "frustum_gain": float(frustum_gain),
        "frustum_grown_m": grown_fp,
        "frustum_bottom_m": grown_bottom,
        "round": is_round,
        "boundary_margin_m": margin,
        "circle_vs_rectangle": float(circle_ratio),
    }
    return FitResult(center=center, dimensions=dims, R=R, diagnostics=diag)
