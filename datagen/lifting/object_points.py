"""Object points: from a 2D mask or box and a metric depth map to a cleaned 3D point set.

Frames and units (ARCHITECTURE.md): camera frame x right, y down, z forward, metres; pixel
(col i, row j) has its centre at (i, j); ``K`` (3, 3) is for the depth map's resolution and
boxes are XYXY pixels at that resolution.

Two sources:

- ``"mask"``: the instance mask, eroded by a radius that shrinks for small masks (so boundary
  pixels, where depth mixes object and background, do not enter, while a thin or tiny mask keeps
  most of its pixels).
- ``"box"`` (Objects365, V3Det: no mask): the box is segmented on a coarse pixel grid into regions
  of smooth depth (cut at depth discontinuities) after removing the support plane (the floor or
  the table the object stands on, which meets the object without a depth step); the region that
  is large and near wins, regions at a similar depth join it. Wall and floor behind the object
  therefore stay out.

Both are then cleaned the same way: statistical outlier removal (mean kNN distance), HDBSCAN on a
random subsample with the labels carried to every point by its nearest clustered neighbour,
keeping the linked group of points that holds the main clusters (see :func:`clean_points`).

Anchors (256) are drawn with weight exp(-alpha * d^2), d the Mahalanobis distance of a point to
the cleaned set's mean under its covariance, alpha = 0.5. This is our reading of the paper's
"Mahalanobis-distance weighting to down-weight outliers": a Gaussian likelihood tempered by
alpha. Without replacement (Gumbel top-k, i.e. successive weighted draws) when there are at least
256 points, with replacement otherwise.

Occlusion ratio (both sources): ``occ / (obj + occ)`` where ``obj`` is the object's 2D region in
pixels (the un-eroded mask, or the box path's foreground region) and ``occ`` counts the pixels of
the object's box (for masks: the box united with the mask's own box) outside that region that are
covered by a nearer surface: they belong to another object's mask whose median depth inside the
box is smaller than the object's median depth, or their depth is nearer than the object's 5th
percentile depth by more than ``occluder_margin_m + occluder_margin_rel * depth``. So it
estimates the share of the object's (amodal, within-box) region that is hidden by things in front.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from sklearn.cluster import HDBSCAN

from datagen.geometry.camera import backproject_depth
from datagen.geometry.gravity import fit_ground_plane_ransac
from datagen.lifting.config import ObjectPointsConfig

__all__ = [
    "ObjectPoints",
    "adaptive_erosion_radius",
    "clean_points",
    "erode_mask_adaptive",
    "extract_object_points",
    "mahalanobis_sq",
    "sample_anchors",
]


@dataclass
class ObjectPoints:
    """Cleaned 3D points of one object, in the camera frame of its image.

    points (N, 3) m, N <= cfg.max_points; anchors (n_anchors, 3) m; n_points: cleaned point count
    before subsampling (estimated as valid region pixels x the share of the working sample that
    survived cleaning); occlusion_ratio in [0, 1]; source "mask" | "box".
    """

    points: np.ndarray
    anchors: np.ndarray
    n_points: int
    occlusion_ratio: float
    source: str


# ----------------------------------------------------------------------------- mask erosion


def adaptive_erosion_radius(mask_area_px: float, cfg: ObjectPointsConfig) -> int:
    """Erosion radius in px for a mask of ``mask_area_px`` pixels, before the keep-share check.

    erosion_frac x the equivalent-disc radius sqrt(area / pi), floored, capped at erosion_max_px:
    a 60 px wide mask is eroded by ~2 px, a 15 px one by 0.
    """
    r_eq = np.sqrt(max(float(mask_area_px), 0.0) / np.pi)
    return int(min(cfg.erosion_max_px, np.floor(cfg.erosion_frac * r_eq)))


def erode_mask_adaptive(mask: np.ndarray, cfg: ObjectPointsConfig) -> tuple[np.ndarray, int]:
    """Erode a bool mask (H, W) by an area-adaptive radius. Returns (eroded (H, W) bool, radius px).

    The radius from :func:`adaptive_erosion_radius` is halved until the eroded mask keeps at least
    ``erosion_min_keep`` of the pixels, so thin masks (poles, legs) are not erased.
    """
    m = np.asarray(mask, dtype=bool)
    area = int(m.sum())
    r = adaptive_erosion_radius(area, cfg)
    m8 = m.astype(np.uint8)
    while r > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        # Border pixels outside the image are treated as mask, so truncation does not erode.
        e = cv2.erode(m8, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)
        if e.sum() >= cfg.erosion_min_keep * area:
            return e, r
        r //= 2
    return m.copy(), 0


# ----------------------------------------------------------------------------- cleaning


def clean_points(points: np.ndarray, cfg: ObjectPointsConfig, rng: np.random.Generator) -> np.ndarray:
    """Statistical outlier removal, then HDBSCAN keeping the object cluster.

    points (N, 3) m -> keep (N,) bool. HDBSCAN runs on at most ``cluster_max_points`` random
    points (it is superlinear). Sample points closer than the gap (max(merge_gap_m,
    merge_gap_spacing x median sample spacing)) are linked; the linked group holding the most
    HDBSCAN-clustered points is the object (parts that HDBSCAN splits, e.g. a chair's legs, or
    marks as noise, e.g. the sparse far side, stay in). Other groups are dropped when smaller
    than ``min_group_share`` of the sample or when their mean depth is behind the object's by
    more than ``behind_m + behind_rel * depth``. Every point is kept when its nearest sample point
    is in a kept group and within the gap. If that keeps less than
    ``min_cluster_keep``, only the outlier removal applies.
    """
    P = np.asarray(points, dtype=np.float64)
    n = P.shape[0]
    keep = np.ones(n, dtype=bool)
    if n <= cfg.sor_k + 1:
        return keep
    tree = cKDTree(P)
    d, _ = tree.query(P, k=cfg.sor_k + 1)
    md = d[:, 1:].mean(axis=1)
    keep &= md <= md.mean() + cfg.sor_std_ratio * md.std()

    idx = np.flatnonzero(keep)
    m = idx.size
    if m < 2 * cfg.hdbscan_min_samples + 2:
        return keep
    sub = idx if m <= cfg.cluster_max_points else rng.choice(idx, cfg.cluster_max_points, replace=False)
    S = P[sub]
    min_cluster = max(5, int(round(cfg.hdbscan_min_cluster_share * S.shape[0])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sklearn's FutureWarning about ``copy``
        labels = HDBSCAN(
            min_cluster_size=min_cluster, min_samples=min(cfg.hdbscan_min_samples, S.shape[0] - 1), copy=True,
            allow_single_cluster=True,  # one object is usually one cluster; without this HDBSCAN splits it
        ).fit_predict(S)
    # HDBSCAN marks the sparse (far, grazing) part of an object as noise, so it does not decide
    # membership alone: sample points are linked when closer than the gap (single linkage), and
    # the linked group holding most clustered points is the object. A sample that is large
    # relative to the object's extent is sparse (a bed top: ~9 cm apart), so the gap scales with
    # the sample's median spacing.
    tree_s = cKDTree(S)
    spacing = float(np.median(tree_s.query(S, k=2)[0][:, 1]))
    gap_m = max(cfg.merge_gap_m, cfg.merge_gap_spacing * spacing)
    pairs = tree_s.query_pairs(gap_m, output_type="ndarray")
    ns = S.shape[0]
    graph = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(ns, ns))
    _, comp = connected_components(graph, directed=False)
    clustered = labels >= 0
    size = np.bincount(comp).astype(np.float64)
    main = int(np.argmax(np.bincount(comp, weights=clustered.astype(np.float64)) + 1e-3 * size))
    # Other groups stay unless they are small debris or lie clearly behind the object (background
    # leaking through the mask): parts of one object (a lamp's pole, a shelf's side) are at its depth.
    z_group = np.bincount(comp, weights=S[:, 2]) / size
    behind = z_group > z_group[main] * (1.0 + cfg.behind_rel) + cfg.behind_m
    kept_groups = (size >= cfg.min_group_share * ns) & ~behind
    kept_groups[main] = True
    dist, nn = tree_s.query(P[idx], k=1)
    ok = kept_groups[comp[nn]] & (dist <= gap_m)
    if ok.mean() < cfg.min_cluster_keep:
        return keep
    keep[idx[~ok]] = False
    return keep


# ----------------------------------------------------------------------------- anchors


def mahalanobis_sq(points: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of each point to the set's mean under its covariance.

    points (N, 3) m -> (N,) unitless. A small ridge (1e-6 m^2 x trace) keeps flat sets invertible.
    """
    P = np.asarray(points, dtype=np.float64)
    mu = P.mean(axis=0)
    X = P - mu
    C = X.T @ X / max(P.shape[0] - 1, 1)
    C += np.eye(3) * (1e-6 * np.trace(C) + 1e-12)
    return np.einsum("ni,ij,nj->n", X, np.linalg.inv(C), X)


def sample_anchors(points: np.ndarray, n: int, alpha: float, rng: np.random.Generator) -> np.ndarray:
    """Mahalanobis-weighted sample of ``n`` points, weight exp(-alpha d^2).

    points (N, 3) m -> (n, 3) m. Without replacement (Gumbel top-k) when N >= n, else with.
    """
    P = np.asarray(points, dtype=np.float64)
    logw = -alpha * mahalanobis_sq(P)
    N = P.shape[0]
    if N >= n:
        keys = logw + rng.gumbel(size=N)
        return P[np.argpartition(-keys, n - 1)[:n]]
    w = np.exp(logw - logw.max())
    return P[rng.choice(N, size=n, replace=True, p=w / w.sum())]


# ----------------------------------------------------------------------------- box path


def _support_plane(
    pts: np.ndarray,
    cfg: ObjectPointsConfig,
    rng: np.random.Generator,
    gravity: np.ndarray | None,
    floor: tuple[np.ndarray, float] | None,
) -> np.ndarray:
    """(N,) bool: points of the floor / support surface (within support_band_m of it, or below it)."""
    band = cfg.support_band_m
    if floor is not None:
        n_down, off = np.asarray(floor[0], dtype=np.float64), float(floor[1])
        return pts @ n_down - off > -band
    if pts.shape[0] < 20:
        return np.zeros(pts.shape[0], dtype=bool)
    down = (0.0, 1.0, 0.0) if gravity is None else np.asarray(gravity, dtype=np.float64)
    # With gravity known, the support is horizontal to within noise; without, the camera's down
    # is only a guess, within the synth / typical pitch range.
    max_angle = 10.0 if gravity is not None else 35.0
    n_down, off, _ = fit_ground_plane_ransac(
        pts, approx_down=down, max_angle_deg=max_angle, distance_threshold=band,
        iterations=cfg.support_iterations, rng=rng, candidate_quantile=0.5, max_score_points=4000,
    )
    if not np.isfinite(off):
        return np.zeros(pts.shape[0], dtype=bool)
    s = pts @ n_down - off
    inl = np.abs(s) < band
    # A support carries the object: almost nothing lies below it. A table top found while the
    # floor under it is visible fails this, and so does a plane through the object itself.
    if inl.mean() < cfg.support_min_share or np.mean(s > 3 * band) > 0.02:
        return np.zeros(pts.shape[0], dtype=bool)
    return s > -band


def _box_foreground(
    depth_crop: np.ndarray,
    K_crop: np.ndarray,
    cfg: ObjectPointsConfig,
    rng: np.random.Generator,
    gravity: np.ndarray | None,
    floor: tuple[np.ndarray, float] | None,
    other_crops: list[np.ndarray],
) -> tuple[np.ndarray, int, float]:
    """Foreground of a box crop. Returns (points (M, 3) m on the grid, stride px, occlusion ratio)."""
    h, w = depth_crop.shape
    s = max(1, int(np.ceil(max(h, w) / cfg.box_grid_px)))
    pts, pix = backproject_depth(depth_crop, K_crop, stride=s)
    if pts.shape[0] == 0:
        return pts, s, 0.0
    gi, gj = pix[:, 1] // s, pix[:, 0] // s  # grid row, col
    gh, gw = (h + s - 1) // s, (w + s - 1) // s
    floor_pt = _support_plane(pts, cfg, rng, gravity, floor)

    z = np.zeros((gh, gw))
    z[gi, gj] = pts[:, 2]
    cand = np.zeros((gh, gw), dtype=bool)
    cand[gi[~floor_pt], gj[~floor_pt]] = True
    # A cell is an edge when its depth differs from a 4-neighbour by more than the threshold;
    # edge cells (depth steps and the flying pixels on them) are dropped, cutting the regions.
    thr = np.maximum(cfg.edge_abs_m, cfg.edge_rel * z) * np.sqrt(s)
    edge = np.zeros_like(cand)
    dx = np.abs(np.diff(z, axis=1)) > np.minimum(thr[:, 1:], thr[:, :-1])
    dx &= cand[:, 1:] & cand[:, :-1]
    dy = np.abs(np.diff(z, axis=0)) > np.minimum(thr[1:], thr[:-1])
    dy &= cand[1:] & cand[:-1]
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:] |= dy
    edge[:-1] |= dy
    n_lab, lab = cv2.connectedComponents((cand & ~edge).astype(np.uint8), connectivity=4)
    if n_lab <= 1:
        return pts[~floor_pt], s, 0.0
    lab_pt = lab[gi, gj]
    cnt = np.bincount(lab_pt, minlength=n_lab).astype(np.float64)
    zsum = np.bincount(lab_pt, weights=pts[:, 2], minlength=n_lab)
    cnt[0] = 0.0
    zmean = np.where(cnt > 0, zsum / np.maximum(cnt, 1), np.inf)
    big = cnt >= max(3.0, cfg.min_component_share * pts.shape[0])
    if not np.any(big):
        big = cnt == cnt.max()
    z_near = zmean[big].min()
    # The box is drawn around the object, so its centre is more likely on the object than an
    # occluder or background entering from the sides: weight by the share of cells in the central
    # half of the box.
    central = (np.abs(gi - 0.5 * (gh - 1)) <= 0.25 * gh) & (np.abs(gj - 0.5 * (gw - 1)) <= 0.25 * gw)
    c_share = np.bincount(lab_pt, weights=central.astype(np.float64), minlength=n_lab) / np.maximum(cnt, 1)
    score = np.where(big, cnt * (cfg.central_weight + c_share) * np.exp(-(zmean - z_near) / cfg.near_scale_m), -1.0)
    best = int(np.argmax(score))
    sel_lab = big & (np.abs(zmean - zmean[best]) <= cfg.keep_depth_m)
    fg = sel_lab[lab_pt]
    if fg.sum() == 0:
        return pts[:0], s, 0.0

    # Occluders on the grid: not foreground, not floor, and clearly nearer, or in a nearer mask.
    zf = pts[fg, 2]
    z_front = np.quantile(zf, 0.05)
    occ = ~fg & ~floor_pt & (pts[:, 2] < z_front - cfg.occluder_margin_m - cfg.occluder_margin_rel * z_front)
    z_med = float(np.median(zf))
    for om in other_crops:
        o = om[gi, gj] & ~fg
        if np.any(o) and np.median(pts[o, 2]) < z_med:
            occ |= o
    n_occ = float(occ.sum())
    return pts[fg], s, n_occ / (n_occ + float(fg.sum()))


# ----------------------------------------------------------------------------- main entry


def _crop_bounds(box_xyxy: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Integer crop [x0, x1) x [y0, y1) covering the pixel centres inside the box, clipped to the image."""
    H, W = shape
    b = np.asarray(box_xyxy, dtype=np.float64)
    x0 = int(np.clip(np.ceil(b[0] - 1e-9), 0, W))
    y0 = int(np.clip(np.ceil(b[1] - 1e-9), 0, H))
    x1 = int(np.clip(np.floor(b[2] + 1e-9) + 1, 0, W))
    y1 = int(np.clip(np.floor(b[3] + 1e-9) + 1, 0, H))
    return x0, y0, x1, y1


def extract_object_points(
    depth_m: np.ndarray,
    K: np.ndarray,
    box_xyxy: np.ndarray,
    mask: np.ndarray | None,
    other_masks: list[np.ndarray] | None,
    cfg: ObjectPointsConfig,
    rng: np.random.Generator,
    gravity: np.ndarray | None = None,
    floor: tuple[np.ndarray, float] | None = None,
) -> ObjectPoints:
    """Cleaned 3D points, anchors and occlusion ratio of one annotated object.

    depth_m (H, W) float m (0 or non-finite = no measurement); K (3, 3) px at that resolution;
    box_xyxy (4,) px at that resolution; mask (H, W) bool or None (then the box-only path);
    other_masks: masks (H, W) bool of the image's other objects, for the occlusion ratio (None or
    empty: depth alone); gravity (3,) unit down vector in the camera frame and floor
    (normal_down (3,), offset m) with normal_down . x = offset, both optional, used by the box-only
    path to find the support plane (without them: a RANSAC plane fit within the box around the
    camera's down). rng seeds every random choice.
    Raises ValueError("too few points: ...") with fewer than cfg.min_points cleaned points.
    """
    depth = np.asarray(depth_m)
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    x0, y0, x1, y1 = _crop_bounds(box_xyxy, (H, W))
    m_full = None
    if mask is not None:
        m_full = np.asarray(mask, dtype=bool)
        if m_full.shape != (H, W):
            raise ValueError(f"mask shape {m_full.shape} != depth shape {(H, W)}")
        rows, cols = np.flatnonzero(m_full.any(axis=1)), np.flatnonzero(m_full.any(axis=0))
        if rows.size == 0:
            m_full = None
        else:
            # The mask may reach slightly past a loose box; crop to the union.
            x0, x1 = min(x0, int(cols[0])), max(x1, int(cols[-1]) + 1)
            y0, y1 = min(y0, int(rows[0])), max(y1, int(rows[-1]) + 1)
    if x1 <= x0 or y1 <= y0:
        raise ValueError("too few points: empty box")
    D = depth[y0:y1, x0:x1]
    Kc = K.copy()
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    others = [np.asarray(o, dtype=bool)[y0:y1, x0:x1] for o in (other_masks or []) if o is not None]

    if m_full is not None:
        source = "mask"
        mc = m_full[y0:y1, x0:x1]
        er, _ = erode_mask_adaptive(mc, cfg)
        region = er & np.isfinite(D) & (D > 0)
        n_region = int(region.sum())
        if n_region > cfg.max_points:
            # Subsample pixels before lifting: large masks hold 10^5 pixels, the fit needs 10^3.
            flat = np.flatnonzero(region)
            region = np.zeros(region.shape, dtype=bool)
            region.flat[rng.choice(flat, cfg.max_points, replace=False)] = True
        pts, _ = backproject_depth(D, Kc, mask=region)
        occ_ratio = _mask_occlusion(D, mc, pts[:, 2] if pts.size else np.zeros(0), others, cfg)
        scale = n_region / max(pts.shape[0], 1)
    else:
        source = "box"
        pts, stride, occ_ratio = _box_foreground(D, Kc, cfg, rng, gravity, floor, others)
        n_grid = pts.shape[0]
        if n_grid > cfg.max_points:
            pts = pts[np.sort(rng.choice(n_grid, cfg.max_points, replace=False))]
        scale = n_grid * stride * stride / max(pts.shape[0], 1)

    if pts.shape[0] < cfg.min_points:
        raise ValueError(f"too few points: {pts.shape[0]} valid {source} points < {cfg.min_points}")
    keep = clean_points(pts, cfg, rng)
    pts = pts[keep]
    if pts.shape[0] < cfg.min_points:
        raise ValueError(f"too few points: {pts.shape[0]} cleaned {source} points < {cfg.min_points}")
    anchors = sample_anchors(pts, cfg.n_anchors, cfg.mahalanobis_alpha, rng)
    return ObjectPoints(
        points=pts,
        anchors=anchors,
        n_points=int(round(pts.shape[0] * scale)),
        occlusion_ratio=float(np.clip(occ_ratio, 0.0, 1.0)),
        source=source,
    )


def _mask_occlusion(
    D: np.ndarray, mc: np.ndarray, z_obj: np.ndarray, others: list[np.ndarray], cfg: ObjectPointsConfig
) -> float:
    """occ / (mask area + occ) on a crop: see the module docstring. D, mc (h, w); z_obj (n,) m."""
    area = float(mc.sum())
    if area == 0:
        return 0.0
    valid = np.isfinite(D) & (D > 0)
    outside = ~mc
    occ = np.zeros_like(mc)
    if z_obj.size:
        z_front = float(np.quantile(z_obj, 0.05))
        z_med = float(np.median(z_obj))
        occ |= outside & valid & (D < z_front - cfg.occluder_margin_m - cfg.occluder_margin_rel * z_front)
        for om in others:
            o = om & outside
            ov = o & valid
            if np.any(ov) and np.median(D[ov]) < z_med:
                occ |= o
    n_occ = float(occ.sum())
    return n_occ / (area + n_occ)
