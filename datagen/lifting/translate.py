"""Translation refinement of a lifted 3D box: only the centre moves; dimensions and rotation stay.

Frames and units (ARCHITECTURE.md): camera frame x right, y down, z forward, metres; boxes are
centre (3,) m, dims (W, H, L) m and R (3, 3) whose columns are the local axes (x spans L, y spans
H, z spans W); 2D boxes XYXY in pixels; K (3, 3) maps camera points to pixel centres.

The loss of a box with centre c (all terms vectorised over G centres at once):

    L = L3D + w_2d * L2D,   L3D = w_in * L_in + w_tight * L_tight,   (w_in, w_tight, w_2d) = (1, 0.5, 0.5)

Both 3D terms use the robust penalty phi(e) = e^2 / (e^2 + tau^2), tau = robust_scale_rel times
the box's half-diagonal: phi is ~ (e / tau)^2 for small misfits and saturates at 1, so each term
reads as a soft *share* of misfitting points that is smooth (C^1 at e = 0, where the hinge
meets a zero-slope penalty) for L-BFGS-B, and a few background points leaking into the object
mask cannot drag the box far.

- L_in (inclusion): mean over anchors of phi(e_a), with e_a the Euclidean distance by which
  anchor a lies outside the box inflated by ``inclusion_buffer_m`` (0.02 m) on every side
  (0 inside); computed per local axis as ||max(|q| - (h + b_in), 0)|| with q the anchor in box
  coordinates and h the half extents.
- L_tight (tightness, "box faces should be close to the point cloud"): our reading
  (``tightness = "faces_to_cloud"``, the default) is, per *visible* face (its outward side faces
  the camera), the gap between the face and the cloud's extreme towards it (the
  ``tightness_quantile`` / 1 - quantile of the points' coordinates along the face's axis), as
  phi(max(|gap| - b_t, 0)) with b_t = ``tightness_buffer_m`` (0.1 m), averaged over the visible
  faces. Visible faces only, because the points are the depth map's view of the object. A centre
  with the camera inside the box has no visible face and gets L_tight = 1. The alternative
  ``points_to_faces`` (mean over points of phi(max(d_p - b_t, 0)), d_p the distance to the nearest
  visible face) also counts the inner surfaces of open objects (a shelf's boards and back, a
  chair's seat behind its legs) and so pulls such boxes back onto them: on the synthetic eval set
  it cost shelves up to 0.3 of 3D IoU.
- L2D = 1 - GIoU(projected box, 2D box), the projection clipped to the image when an image size
  is given (the annotation of a truncated object is clipped too); 2 where the box does not
  project into the image.

With points on the front surface and the paper's buffers, L3D is flat in a slab about 0.12 m
deep (anchors up to 0.02 m outside, faces up to 0.1 m from the cloud) and L2D picks the depth
inside it; the buffers therefore decide how far the points may overrule the 2D box.

Search: a 5 x 5 x 5 grid of centres spanning +-grid_scale * extent / 2 about the start along each
*box* axis (one vectorised evaluation; being separable per axis, its 3D terms are broadcast sums
of per-axis work), then L-BFGS-B (max 100 iterations, ftol 1e-6) from the best grid point with a
central-difference gradient (the 7 stencil centres are again one call). The optimisation
variable is the offset in half-extent units, which conditions the problem alike for a cup and a
bus. The IoU term makes the optimum a kink, where L-BFGS-B's line searches shrink without ftol
ever triggering, so it also stops after two iterations that each move the centre by less than
``xtol_rel`` half-extents (ours). The loss sees evenly strided subsets of at most 256 anchors
and 256 points, which keeps one evaluation of the 7 stencil centres at ~0.2 ms.

Acceptance (ours): the optimised centre replaces the input only when it lowers the loss by at
least ``min_improvement`` (0.03, as for the rotation's yaw); else the input is kept (method
"kept"). A candidate fitted to the same points and 2D box sits near the loss's floor already, and
there the remaining gain is the loss's bias (a box 5 % too small slides 5 % closer to fill the 2D
box, which at 3 m is 15 cm): on the synthetic eval sets accepting every gain lowered the median
3D IoU of refined ransac_pca boxes by 0.04-0.07. Model candidates at a wrong depth gain far more.

Adaptive switch (our reading of the paper, which does not say which IoU is compared): when the
optimised box's projected 2D IoU with the annotation is below ``switch_iou`` (0.4), the points
are not trusted and the height-scaled start is used instead (see :func:`height_scaled_center`).

Percentile depth scaling (ours, mainly for model candidates): before the grid, the start is moved
along its ray when the ``depth_percentile``-th percentile of the object points' depths and of the
box's surface depths along the same pixel rays disagree by more than ``depth_ratio_threshold``
(see :func:`percentile_depth_scale`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.optimize import minimize

from datagen.geometry.boxes import box_corners, cylinder_rim_points, local_extents
from datagen.geometry.camera import clip_boxes_xyxy, project_boxes, project_points
from datagen.geometry.iou import giou_2d, iou_2d
from datagen.lifting.refine_config import TranslateConfig

__all__ = [
    "TranslationResult",
    "box_fit_loss",
    "box_fit_loss_terms",
    "height_scaled_center",
    "optimize_translation",
    "percentile_depth_scale",
    "refine_center",
]

ImageSize = tuple[float, float] | np.ndarray | None
# The outline whose projection is compared with the 2D box: a box's, or (round objects) the
# inscribed upright cylinder's.
Shape = Literal["cuboid", "cylinder"]


@dataclass
class TranslationResult:
    """Outcome of :func:`optimize_translation`.

    center (3,) m, camera frame. method: "optimised" (grid + L-BFGS-B), "percentile_scaled" (the
    start was first moved by percentile depth scaling, then optimised), "kept" (the optimum
    lowered the loss by less than ``min_improvement``: the input centre stays) or "height_scaled"
    (the adaptive switch rejected the box). loss_before / loss_after: the loss of the input
    centre and of the returned one. iou2d: projected-box IoU with the 2D box after.
    diagnostics: per-step figures (grid and L-BFGS-B losses, iterations, both IoUs, scale factors).
    """

    center: np.ndarray
    method: str
    loss_before: float
    loss_after: float
    iou2d: float
    diagnostics: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------------ helpers


def _strided(x: np.ndarray, n: int) -> np.ndarray:
    """At most n rows of x (N, 3), evenly strided: deterministic, and spatially even for the
    row-major point clouds that back-projection produces."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    if x.shape[0] <= n:
        return x
    return x[np.linspace(0, x.shape[0] - 1, n).round().astype(np.int64)]


def _local(x: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Camera-frame vectors into box coordinates, axis first for contiguous per-axis work.

    x (N, 3), R (3, 3) -> (3, 1, N); R (G, 3, 3) -> (3, G, N).
    """
    if R.ndim == 2:
        return np.ascontiguousarray((x @ R).T)[:, None, :]
    return np.ascontiguousarray(np.einsum("nk,gkj->jgn", x, R))


def _projected_xyxy(
    centers: np.ndarray, dims: np.ndarray, R: np.ndarray, K: np.ndarray, image_size: ImageSize, near: float,
    shape: Shape = "cuboid",
) -> np.ndarray:
    """2D boxes (G, 4) px of G cuboids, clipped to the image when image_size is given, NaN if empty.

    When every corner lies beyond the near plane, project_boxes reduces to the bounds of the
    projected corners; that case (nearly all calls of the optimiser) skips its edge clipping.
    shape "cylinder": the bounds of the inscribed upright cylinder's rims instead (a round
    object's silhouette), falling back to the cuboid's when a rim point is nearer than ``near``.
    """
    outline = box_corners if shape == "cuboid" else cylinder_rim_points
    if R.ndim == 2:  # one rotation: the outline is the centres plus fixed offsets
        corners = centers[:, None, :] + outline(np.zeros(3), dims, R)
    else:
        corners = outline(centers, dims, R)  # (G, 8 | 2n, 3)
    if corners[..., 2].min() >= near:
        uv = project_points(corners, K)
        xyxy = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=-1)
        return xyxy if image_size is None else clip_boxes_xyxy(xyxy, image_size)
    G = centers.shape[0]
    return project_boxes(
        centers, np.broadcast_to(dims, (G, 3)), np.broadcast_to(R, (G, 3, 3)), K, image_size, near
    ).clipped_xyxy


def _cloud_extremes(pq: np.ndarray, q: float) -> np.ndarray:
    """Robust extremes of the points along each box axis: (2, 3, G) = the q and 1 - q quantiles.

    pq (3, G, P): points in box coordinates without the centre (as from :func:`_local`); with no
    points (P = 0) the extremes are NaN, and the 3D terms skip L_tight.
    """
    if pq.shape[-1] == 0:
        return np.full((2, *pq.shape[:-1]), np.nan)
    return np.quantile(pq, [q, 1.0 - q], axis=-1)


def _faces_to_cloud(
    ext: np.ndarray, cl: np.ndarray, h: np.ndarray, tau2: float, cfg: TranslateConfig
) -> np.ndarray:
    """L_tight of the faces-to-cloud reading: the mean over the visible faces of
    phi(max(|gap| - b_t, 0)); 1 where no face is visible (the camera inside the box).

    ext (2, 3, 1 | G) from :func:`_cloud_extremes`; cl (3, ...) the centres' box coordinates
    along each axis (G centres, or a grid's (n, n, n)); h (3,) half extents. The camera, at -cl,
    sees the + face of axis k when cl_k < -h_k and the - face when cl_k > h_k; that face lies h_k
    from the centre and the cloud's extreme towards it at hi_k - cl_k (or cl_k - lo_k). All three
    axes at once: the optimisers call this thousands of times per object on a few centres, where
    numpy's per-call cost, not the arithmetic, is the time. Returns cl's shape without the axis.
    """
    batch = cl.ndim - 1
    lo, hi = (e.reshape(e.shape[:1] + (1,) * (batch - e.ndim + 1) + e.shape[1:]) for e in (ext[0], ext[1]))
    hk = np.asarray(h, dtype=np.float64).reshape((3,) + (1,) * batch)
    plus, minus = cl < -hk, cl > hk
    gap = np.where(plus, hk - (hi - cl), np.where(minus, hk - (cl - lo), 0.0))
    t = np.maximum(np.abs(gap) - cfg.tightness_buffer_m, 0.0)
    vis = (plus | minus).astype(np.float64)
    f, n = (vis * (t * t / (t * t + tau2))).sum(axis=0), vis.sum(axis=0)
    return np.where(n > 0, f / np.maximum(n, 1.0), 1.0)


def _box_clouds(
    anchors: np.ndarray, points: np.ndarray, R: np.ndarray, cfg: TranslateConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the 3D terms need of the clouds for rotation R, computed once per R and reused by
    every loss call: anchors and points in box coordinates (:func:`_local`) and the points'
    robust extremes per box axis (:func:`_cloud_extremes`, for faces_to_cloud)."""
    pq = _local(points, R)
    return _local(anchors, R), pq, _cloud_extremes(pq, cfg.tightness_quantile)


def _terms_3d(
    aq: np.ndarray, pq: np.ndarray, ext: np.ndarray, c_loc: np.ndarray, h: np.ndarray, tau2: float,
    cfg: TranslateConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """L_in and L_tight of G centres from box coordinates.

    aq (3, 1 | G, A), pq (3, 1 | G, P): anchors and points in box coordinates (without the
    centre), axis first so that the per-axis reductions are sums of three contiguous slices;
    ext (2, 3, 1 | G) the points' extremes (:func:`_box_clouds`); c_loc (G, 3) the centres in box
    coordinates; h (3,) half extents m; tau2 m^2. Returns (l_in (G,), l_tight (G,)).
    """
    G = c_loc.shape[0]
    cl = c_loc.T[:, :, None]  # (3, G, 1)
    hc = h[:, None, None]
    if aq.shape[-1]:
        e = np.maximum(np.abs(aq - cl) - (hc + cfg.inclusion_buffer_m), 0.0)
        l_in = 1.0 - (tau2 / ((e * e).sum(axis=0) + tau2)).mean(axis=-1)
    else:
        l_in = np.zeros(G)
    if pq.shape[-1] and cfg.tightness == "faces_to_cloud":
        l_tight = _faces_to_cloud(ext, cl[..., 0], h, tau2, cfg)
    elif pq.shape[-1]:
        q = pq - cl
        o = np.maximum(np.abs(q) - hc, 0.0)
        o *= o
        # Visible faces: at most one per axis faces the camera (at -cl); a hidden one is at inf.
        hidden = np.where(np.abs(cl) > hc, 0.0, np.inf)
        p = q + np.sign(cl) * hc
        # Distance^2 to face k's rectangle: its normal offset plus the other axes' overshoot.
        d2 = (p * p + hidden + (o.sum(axis=0) - o)).min(axis=0)
        t = np.maximum(np.sqrt(d2) - cfg.tightness_buffer_m, 0.0)
        # 1 - tau^2 / (t^2 + tau^2) is phi(t), and 1 where no face is visible (t = inf).
        l_tight = 1.0 - (tau2 / (t * t + tau2)).mean(axis=-1)
    else:
        l_tight = np.zeros(G)
    return l_in, l_tight


def _terms_3d_grid(
    aq: np.ndarray, pq: np.ndarray, ext: np.ndarray, cl: list[np.ndarray], h: np.ndarray, tau2: float,
    cfg: TranslateConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_terms_3d` on a separable grid, the same formulas per axis.

    aq (3, A), pq (3, P); ext (2, 3, 1) the points' extremes; cl: per axis k the grid's n box
    coordinates, shaped (n, 1, 1, 1), (1, n, 1, 1), (1, 1, n, 1). Each axis' work is done on its
    own (n, N) offsets and only the sums are formed over the n^3 centres. Returns (l_in, l_tight),
    each (n, n, n).
    """
    batch = np.broadcast_shapes(*(c.shape[:-1] for c in cl))
    if aq.shape[-1]:
        e2 = 0.0
        for k in range(3):
            e = np.maximum(np.abs(aq[k] - cl[k]) - (h[k] + cfg.inclusion_buffer_m), 0.0)
            e2 = e2 + e * e
        l_in = 1.0 - (tau2 / (e2 + tau2)).mean(axis=-1)
    else:
        l_in = np.zeros(batch)
    if pq.shape[-1] and cfg.tightness == "faces_to_cloud":
        l_tight = _faces_to_cloud(ext, np.stack(np.broadcast_arrays(*(c[..., 0] for c in cl))), h, tau2, cfg)
    elif pq.shape[-1]:
        over2, perp2 = [], []
        for k in range(3):
            q = pq[k] - cl[k]
            o = np.maximum(np.abs(q) - h[k], 0.0)
            over2.append(o * o)
            p = q + np.sign(cl[k]) * h[k]
            perp2.append(p * p + np.where(np.abs(cl[k]) > h[k], 0.0, np.inf))
        d2 = np.minimum(
            np.minimum(perp2[0] + (over2[1] + over2[2]), over2[0] + perp2[1] + over2[2]),
            over2[0] + over2[1] + perp2[2],
        )
        t = np.maximum(np.sqrt(d2) - cfg.tightness_buffer_m, 0.0)
        l_tight = 1.0 - (tau2 / (t * t + tau2)).mean(axis=-1)
    else:
        l_tight = np.zeros(batch)
    return np.broadcast_to(l_in, batch), np.broadcast_to(l_tight, batch)


def _tau2(dims: np.ndarray, cfg: TranslateConfig) -> float:
    """tau^2 of the robust penalty: (robust_scale_rel * half-diagonal)^2, m^2."""
    return (cfg.robust_scale_rel * 0.5 * float(np.linalg.norm(dims))) ** 2


def _finish(
    l_in: np.ndarray,
    l_tight: np.ndarray,
    centers: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    cfg: TranslateConfig,
    image_size: ImageSize,
    with_iou: bool,
    shape: Shape = "cuboid",
) -> dict[str, np.ndarray]:
    """Add the 2D term for centres (G, 3) to the 3D terms (G,) and assemble the loss."""
    b = _projected_xyxy(centers, dims, R, K, image_size if cfg.clip_to_image else None, cfg.near_m, shape)
    ok = np.all(np.isfinite(b), axis=-1)
    b = np.where(ok[:, None], b, 0.0)
    l3d = cfg.w_in * l_in + cfg.w_tight * l_tight
    l2d = np.where(ok, 1.0 - giou_2d(b, box2d_xyxy), 2.0)
    out = {"l_in": l_in, "l_tight": l_tight, "l3d": l3d, "l2d": l2d, "loss": l3d + cfg.w_2d * l2d}
    if with_iou:
        out["iou2d"] = np.where(ok, iou_2d(b, box2d_xyxy), 0.0)
    return out


def _loss_terms(
    centers: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    anchors: np.ndarray,
    points: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    cfg: TranslateConfig,
    image_size: ImageSize,
    local: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    with_iou: bool = True,
    shape: Shape = "cuboid",
) -> dict[str, np.ndarray]:
    """The loss terms of G boxes sharing dims; anchors and points already subsampled.

    centers (G, 3) m, dims (3,), R (3, 3) or (G, 3, 3); local: the anchors and points in box
    coordinates and the points' extremes from :func:`_box_clouds` when the caller reuses them
    across calls. Returns a dict of (G,) arrays: l_in, l_tight, l3d, l2d, loss and (with_iou) iou2d.
    """
    # Box coordinates by linearity, (x - c) R = x R - c R, so the clouds are rotated once per R.
    c_loc = centers @ R if R.ndim == 2 else np.einsum("gk,gkj->gj", centers, R)  # (G, 3)
    aq, pq, ext = local if local is not None else _box_clouds(anchors, points, R, cfg)
    l_in, l_tight = _terms_3d(aq, pq, ext, c_loc, 0.5 * local_extents(dims), _tau2(dims, cfg), cfg)
    return _finish(l_in, l_tight, centers, dims, R, box2d_xyxy, K, cfg, image_size, with_iou, shape)


def _grid_terms(
    c0: np.ndarray,
    ticks: np.ndarray,
    args: tuple,
    local: tuple[np.ndarray, np.ndarray, np.ndarray],
    cfg: TranslateConfig,
    image_size: ImageSize,
    shape: Shape = "cuboid",
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Loss terms on the separable grid c = c0 + R (u * h), u in ticks^3, in one evaluation.

    c0 (3,) m; ticks (n,) offsets in half-extent units. Since R is orthonormal the grid's box
    coordinates are c0 R + u * h: each axis needs only its n offsets, and the 3D terms of all n^3
    centres come from broadcast sums of per-axis (n, N) arrays. Returns (grid offsets u (n^3, 3)
    in 'ij' order, dict of (n^3,) arrays as in :func:`_loss_terms`).
    """
    dims, R = args[0], args[1]
    h = 0.5 * local_extents(dims)
    n = ticks.shape[0]
    c0_loc = c0 @ R
    cl = [(c0_loc[k] + ticks * h[k]).reshape([n if j == k else 1 for j in range(3)] + [1]) for k in range(3)]
    aq, pq = (x.reshape(3, -1) for x in local[:2])
    l_in, l_tight = _terms_3d_grid(aq, pq, local[2], cl, h, _tau2(dims, cfg), cfg)
    grid_u = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)
    centers = c0 + (grid_u * h) @ R.T
    terms = _finish(l_in.reshape(-1), l_tight.reshape(-1), centers, dims, R, args[4], args[5], cfg, image_size, False,
                    shape)
    return grid_u, terms


def _prepare(
    dims: np.ndarray, R: np.ndarray, anchors: np.ndarray, points: np.ndarray, box2d_xyxy: np.ndarray,
    K: np.ndarray, cfg: TranslateConfig,
) -> tuple[np.ndarray, ...]:
    return (
        np.asarray(dims, dtype=np.float64).reshape(3),
        np.asarray(R, dtype=np.float64),
        _strided(anchors, cfg.max_loss_anchors),
        _strided(points, cfg.max_loss_points),
        np.asarray(box2d_xyxy, dtype=np.float64).reshape(4),
        np.asarray(K, dtype=np.float64).reshape(3, 3),
    )


# ------------------------------------------------------------------------------------ losses


def box_fit_loss_terms(
    centers: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    anchors: np.ndarray,
    points: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    cfg: TranslateConfig,
    image_size: ImageSize = None,
    shape: Shape = "cuboid",
) -> dict[str, np.ndarray]:
    """All terms of the translation loss (module docstring) for G candidate centres.

    centers (G, 3) m; dims (3,) = (W, H, L) m; R (3, 3), or (G, 3, 3) for one rotation per
    centre; anchors (A, 3) m and points (P, 3) m in the camera frame (either may be empty; at most
    ``cfg.max_loss_anchors`` / ``cfg.max_loss_points`` evenly strided rows are used);
    box2d_xyxy (4,) px; K (3, 3); image_size (w, h) px or None (no clipping).
    Returns (G,) arrays: "l_in", "l_tight", "l3d", "l2d", "loss" (unitless) and "iou2d".
    """
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    return _loss_terms(c, *_prepare(dims, R, anchors, points, box2d_xyxy, K, cfg), cfg, image_size, shape=shape)


def box_fit_loss(
    centers: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    anchors: np.ndarray,
    points: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    cfg: TranslateConfig,
    image_size: ImageSize = None,
    shape: Shape = "cuboid",
) -> np.ndarray:
    """L = w_in L_in + w_tight L_tight + w_2d L2D for G centres in one vectorised evaluation.

    Shapes as in :func:`box_fit_loss_terms`; returns (G,) unitless losses.
    """
    return box_fit_loss_terms(centers, dims, R, anchors, points, box2d_xyxy, K, cfg, image_size, shape)["loss"]


# ------------------------------------------------------------------------------------ scaling


def height_scaled_center(
    center: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    cfg: TranslateConfig,
    image_size: ImageSize = None,
    shape: Shape = "cuboid",
) -> tuple[np.ndarray, float]:
    """The height-based scaling method: move the centre along its camera ray to fit the 2D size.

    The paper's size ratio of the 2D box to the projected box is
        s = w_h * (h_2D / h_proj) + (1 - w_h) * (w_2D / w_proj),   w_h = cfg.height_weight (0.7),
    and since a projection's size goes as 1 / depth, the centre is *divided* by it: c' = c / s.
    A box that projects too large (s < 1) moves away, one that projects too small comes closer;
    the centre's own pixel does not move. Perspective makes one pass inexact for near boxes, so
    the step is repeated ``cfg.height_scale_iters`` times.

    center (3,) m, dims (3,) = (W, H, L) m, R (3, 3), box2d_xyxy (4,) px, K (3, 3), image_size
    (w, h) or None. Returns (centre (3,) m, total depth factor c'_z / c_z).
    """
    c0 = np.asarray(center, dtype=np.float64).reshape(3)
    c = c0.copy()
    b2 = np.asarray(box2d_xyxy, dtype=np.float64).reshape(4)
    w2, h2 = b2[2] - b2[0], b2[3] - b2[1]
    for _ in range(cfg.height_scale_iters):
        pb = _projected_xyxy(c[None], np.asarray(dims, np.float64), np.asarray(R, np.float64), K,
                             image_size if cfg.clip_to_image else None, cfg.near_m, shape)[0]
        wp, hp = pb[2] - pb[0], pb[3] - pb[1]
        if not (np.isfinite(pb).all() and wp > 0 and hp > 0 and w2 > 0 and h2 > 0):
            break
        s = cfg.height_weight * h2 / hp + (1.0 - cfg.height_weight) * w2 / wp
        c = c / s
    return c, float(c[2] / c0[2]) if c0[2] != 0 else 1.0


def percentile_depth_scale(
    center: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    points: np.ndarray,
    cfg: TranslateConfig,
) -> tuple[float, float, float]:
    """Depth factor that makes the box's surface depth agree with the depth map's.

    Each object point p (P, 3) m defines a pixel ray {t * p}; where the ray enters the box (slab
    test) the box's surface depth is t_enter * p_z. z_points and z_box are the
    ``cfg.depth_percentile``-th percentiles of p_z and of t_enter * p_z over the rays that hit the
    box (with fewer than ``cfg.min_percentile_rays`` hits: the percentile of all p_z against the
    entry depth of the ray through the centre). When max(z_points / z_box, z_box / z_points)
    exceeds ``cfg.depth_ratio_threshold``, the centre should slide along its ray by the depth gap:
    factor k = (c_z + z_points - z_box) / c_z (a shift of the whole box moves every entry depth by
    about the same amount). Otherwise k = 1.

    center (3,) m, dims (3,), R (3, 3). Returns (k, z_points, z_box); k = 1 with NaN depths when
    there are no points or nothing can be compared.
    """
    c = np.asarray(center, dtype=np.float64).reshape(3)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1) & (pts[:, 2] > 0)]
    if pts.shape[0] == 0 or c[2] <= 0:
        return 1.0, float("nan"), float("nan")
    h = 0.5 * local_extents(dims)
    R = np.asarray(R, dtype=np.float64)
    o = -c @ R  # camera in box coordinates

    def entry(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-h - o) / dirs, (h - o) / dirs
        t_near = np.fmax.reduce(np.fmin(t1, t2), axis=-1)
        t_far = np.fmin.reduce(np.fmax(t1, t2), axis=-1)
        return t_near, (t_near <= t_far) & (t_near > 0)

    t_near, hit = entry(pts @ R)
    p = cfg.depth_percentile
    if hit.sum() >= cfg.min_percentile_rays:
        z_pts = float(np.percentile(pts[hit, 2], p))
        z_box = float(np.percentile(t_near[hit] * pts[hit, 2], p))
    else:
        tc, hc = entry((c @ R)[None])
        if not hc[0]:
            return 1.0, float("nan"), float("nan")
        z_pts = float(np.percentile(pts[:, 2], p))
        z_box = float(tc[0] * c[2])
    ratio = max(z_pts / z_box, z_box / z_pts)
    if ratio <= cfg.depth_ratio_threshold:
        return 1.0, z_pts, z_box
    k = (c[2] + z_pts - z_box) / c[2]
    return (float(k) if k > 0 else 1.0), z_pts, z_box


# ------------------------------------------------------------------------------------ optimiser


def _stencil(step: float) -> np.ndarray:
    """(7, 3) offsets: the point itself, then +-step along each axis (central differences)."""
    return np.concatenate([np.zeros((1, 3)), np.repeat(np.eye(3), 2, axis=0) * np.tile([step, -step], 3)[:, None]])


def _lbfgs(
    c0: np.ndarray,
    u0: np.ndarray,
    max_iter: int,
    args: tuple,
    local: tuple[np.ndarray, np.ndarray, np.ndarray],
    cfg: TranslateConfig,
    image_size: ImageSize,
    shape: Shape = "cuboid",
) -> tuple[np.ndarray, float, int, int]:
    """L-BFGS-B over the centre offset u (3,) in half-extent units along the box axes.

    c = c0 + R (u * h). The gradient is a central difference whose 7 stencil centres are one
    vectorised loss call. Returns (centre (3,), loss, iterations, loss calls).
    """
    dims, R = args[0], args[1]
    h = 0.5 * local_extents(dims)
    step = cfg.fd_step_rel
    stencil = _stencil(step)

    def fun(u: np.ndarray) -> tuple[float, np.ndarray]:
        c = c0 + ((u + stencil) * h) @ R.T
        f = _loss_terms(c, *args, cfg, image_size, local=local, with_iou=False, shape=shape)["loss"]
        return float(f[0]), (f[1::2] - f[2::2]) / (2.0 * step)

    if max_iter <= 0:
        return c0 + (u0 * h) @ R.T, fun(u0)[0], 0, 1
    last, still = [np.asarray(u0, dtype=np.float64)], [0]

    def stop_when_still(intermediate_result) -> None:
        # IoU terms make the minimum a kink, where L-BFGS-B's line searches shrink to nothing
        # long before ftol triggers: stop after two iterations in a row that each move the
        # centre by < xtol (one alone also happens on the way, at a kink far from the optimum).
        x = intermediate_result.x
        still[0] = still[0] + 1 if np.max(np.abs(x - last[0])) < cfg.xtol_rel else 0
        last[0] = x.copy()
        if still[0] >= 2:
            raise StopIteration

    res = minimize(
        fun, u0, jac=True, method="L-BFGS-B", callback=stop_when_still if cfg.xtol_rel > 0 else None,
        options={"maxiter": max_iter, "ftol": cfg.ftol, "maxls": cfg.max_line_search},
    )
    u = res.x if np.isfinite(res.fun) else u0
    return c0 + (u * h) @ R.T, float(res.fun), int(res.nit), int(res.nfev)


def refine_center(
    center: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    anchors: np.ndarray,
    points: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    image_size: ImageSize,
    cfg: TranslateConfig,
    max_iter: int | None = None,
    loss_at_start: float | None = None,
    shape: Shape = "cuboid",
) -> tuple[np.ndarray, float]:
    """L-BFGS-B alone (no grid, no switch) from ``center``: the local step of the translation.

    Shapes as in :func:`optimize_translation`; max_iter defaults to ``cfg.max_iter``;
    loss_at_start, when the caller knows it, saves one evaluation. Returns (centre (3,) m, its
    loss); the start is returned when the optimiser does not improve on it.
    """
    args = _prepare(dims, R, anchors, points, box2d_xyxy, K, cfg)
    local = _box_clouds(args[2], args[3], args[1], cfg)
    c0 = np.asarray(center, dtype=np.float64).reshape(3)
    f0 = loss_at_start
    if f0 is None:
        f0 = float(_loss_terms(c0[None], *args, cfg, image_size, local=local, with_iou=False, shape=shape)["loss"][0])
    c, f, _, _ = _lbfgs(c0, np.zeros(3), cfg.max_iter if max_iter is None else max_iter, args, local, cfg, image_size,
                        shape)
    return (c, f) if f < f0 else (c0, f0)


def optimize_translation(
    center: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    anchors: np.ndarray,
    points: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    image_size: ImageSize,
    cfg: TranslateConfig,
    shape: Shape = "cuboid",
) -> TranslationResult:
    """Refine a box's centre against its object points and its 2D box (module docstring).

    center (3,) m, dims (3,) = (W, H, L) m, R (3, 3): the start, camera frame. anchors (A, 3) m
    (from ``datagen.lifting.object_points.sample_anchors``), points (P, 3) m: the object's back-projected points
    (either may be empty; then only the 2D term guides). box2d_xyxy (4,) px, K (3, 3), image_size
    (w, h) px or None. Steps: percentile depth scaling of the start, the 125-centre grid, L-BFGS-B
    from its best point, the adaptive switch. Dimensions and rotation are never changed. Every
    step sees the same evenly strided subsets (``cfg.max_loss_anchors``, ``cfg.max_loss_points``).
    """
    args = _prepare(dims, R, anchors, points, box2d_xyxy, K, cfg)
    dims_, R_ = args[0], args[1]
    c_in = np.asarray(center, dtype=np.float64).reshape(3)
    h = 0.5 * local_extents(dims_)
    diag: dict[str, float] = {}
    local = _box_clouds(args[2], args[3], R_, cfg)

    def terms(c: np.ndarray) -> dict[str, np.ndarray]:
        return _loss_terms(np.atleast_2d(c), *args, cfg, image_size, local=local, shape=shape)

    c0, pct = c_in, False
    if cfg.percentile_scaling:
        k, z_pts, z_box = percentile_depth_scale(c_in, dims_, R_, args[3], cfg)
        diag.update(percentile_factor=k, percentile_z_points=z_pts, percentile_z_box=z_box)
        if k != 1.0:
            c0, pct = c_in * k, True

    n = cfg.grid_steps
    ticks = np.linspace(-cfg.grid_scale, cfg.grid_scale, n) if n > 1 else np.zeros(1)
    grid_u, grid = _grid_terms(c0, ticks, args, local, cfg, image_size, shape)
    grid_loss = grid["loss"]
    best = int(np.argmin(grid_loss))
    diag.update(grid_best_loss=float(grid_loss[best]), grid_start_loss=float(grid_loss[len(grid_u) // 2]))
    # With an odd grid and no percentile move the grid's middle is the input centre itself.
    same = not pct and n % 2 == 1
    loss_before = float(grid_loss[len(grid_u) // 2]) if same else float(terms(c_in)["loss"][0])

    c_opt, _, nit, nfev = _lbfgs(c0, grid_u[best], cfg.max_iter, args, local, cfg, image_size, shape)
    t_opt = terms(c_opt)
    if t_opt["loss"][0] > grid_loss[best]:  # a failed line search must not lose the grid's answer
        c_opt = c0 + (grid_u[best] * h) @ R_.T
        t_opt = terms(c_opt)
    diag.update(lbfgs_iters=float(nit), lbfgs_calls=float(nfev), loss_optimised=float(t_opt["loss"][0]))
    kept = loss_before - float(t_opt["loss"][0]) < cfg.min_improvement
    if kept:
        # A gain this small is within the loss's own bias (a box a few per cent too small moves
        # closer to fill the 2D box; a non-cuboid projects wider than its outline), so it is no
        # evidence of a better centre; a percentile move that does not pay is not kept either.
        c_opt, t_opt, pct = c_in, terms(c_in), False
    iou_opt = float(t_opt["iou2d"][0])
    diag["iou2d_optimised"] = iou_opt

    c_out, t_out = c_opt, t_opt
    method = "kept" if kept else ("percentile_scaled" if pct else "optimised")
    if cfg.adaptive_switch and iou_opt < cfg.switch_iou:
        c_h, factor = height_scaled_center(c_in, dims_, R_, args[4], args[5], cfg, image_size, shape)
        c_out, t_out, method = c_h, terms(c_h), "height_scaled"
        diag.update(height_factor=factor, iou2d_height_scaled=float(t_out["iou2d"][0]))

    diag.update({k: float(t_out[k][0]) for k in ("l_in", "l_tight", "l2d")})
    return TranslationResult(
        center=c_out,
        method=method,
        loss_before=loss_before,
        loss_after=float(t_out["loss"][0]),
        iou2d=float(t_out["iou2d"][0]),
        diagnostics=diag,
    )
