"""Generator mesh_complete on ray-cast scenes with known boxes: a partly hidden object is completed
(its hidden bottom down to the floor, its hidden side by symmetry) where ransac_pca keeps to the
visible part; a cup on a table is not pushed through the table."""

from __future__ import annotations

import numpy as np

from datagen.geometry.camera import backproject_depth
from datagen.geometry.iou import iou_3d
from datagen.lifting.config import RansacPcaConfig
from datagen.lifting.mesh_complete import (
    HIDDEN,
    OCCLUDED,
    SURFACE,
    VIOLATION,
    MeshCompleteConfig,
    classify_points,
    fit_mesh_complete,
    view_evidence,
)
from datagen.lifting.object_points import ObjectPoints
from datagen.lifting.ransac_pca import fit_ransac_pca

W, H = 320, 240
K = np.array([[260.0, 0.0, 159.5], [0.0, 260.0, 119.5], [0.0, 0.0, 1.0]])
G = np.array([0.0, 1.0, 0.0])  # level camera: gravity is the camera's y
FLOOR_Y = 1.3  # the floor plane y = 1.3 m (camera 1.3 m above it)
FLOOR = (np.array([0.0, 1.0, 0.0]), FLOOR_Y)


def render(boxes: list[tuple], wall_z: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) m and object index (H, W) (-1 = floor / wall) of axis-aligned boxes (lo, hi) (3,) m
    in the camera frame over a floor (y = FLOOR_Y) and a back wall (z = wall_z): ray casting. A box
    given as (lo, hi, k) belongs to object k (several boxes make one object), else to its own index."""
    jj, ii = np.mgrid[0:H, 0:W]
    d = np.stack([(ii - K[0, 2]) / K[0, 0], (jj - K[1, 2]) / K[1, 1], np.ones_like(ii, dtype=float)], -1)
    t_best = np.full((H, W), np.inf)
    idx = np.full((H, W), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 1] > 0, FLOOR_Y / d[..., 1], np.inf)
        t_best = np.minimum(t_best, np.minimum(t_floor, wall_z))
        for j, b in enumerate(boxes):
            lo, hi, k = (b[0], b[1], b[2] if len(b) > 2 else j)
            t0, t1 = (lo - 0.0) / d, (hi - 0.0) / d
            tn = np.max(np.minimum(t0, t1), -1)
            tf = np.min(np.maximum(t0, t1), -1)
            hit = (tn <= tf) & (tn > 0) & (tn < t_best)
            t_best = np.where(hit, tn, t_best)
            idx = np.where(hit, k, idx)
    return (t_best * d[..., 2]).astype(np.float32), idx


def object_view(depth: np.ndarray, idx: np.ndarray, k: int) -> tuple[ObjectPoints, np.ndarray, np.ndarray]:
    """The points, mask and modal 2D box (XYXY px) of object k as the candidates stage would see them."""
    mask = idx == k
    rows, cols = np.nonzero(mask)
    box = np.array([cols.min() - 0.5, rows.min() - 0.5, cols.max() + 0.5, rows.max() + 0.5])
    pts, _ = backproject_depth(depth, K, mask=mask)
    obj = ObjectPoints(points=pts, anchors=pts[:256], n_points=len(pts), occlusion_ratio=0.0, source="mask",
                       box_xyxy=box, K=K, image_size=(W, H), boundary_px=0.0)
    return obj, mask, box


def aabb_iou(fit, lo, hi) -> float:
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    ext = hi - lo
    return float(iou_3d(fit.center, fit.dimensions, fit.R, 0.5 * (lo + hi), np.array([ext[2], ext[1], ext[0]]),
                        np.eye(3)))


def fits(boxes, k):
    depth, idx = render(boxes)
    obj, mask, box = object_view(depth, idx, k)
    cfg = MeshCompleteConfig()
    ev = view_evidence(depth, K, box, mask, cfg.claim_dilate_px)
    mc = fit_mesh_complete(obj, G, ev, cfg, np.random.default_rng(0), floor=FLOOR)
    rp = fit_ransac_pca(obj, G, RansacPcaConfig(), np.random.default_rng(0), floor=FLOOR)
    return mc, rp, (depth, idx, ev)


def test_hidden_bottom_is_completed_down_to_the_floor():
    cabinet = (np.array([-0.5, 0.3, 4.0]), np.array([0.5, FLOOR_Y, 4.6]))  # 1 m tall, on the floor
    occluder = (np.array([-1.0, 0.6, 2.8]), np.array([1.0, FLOOR_Y, 3.1]))  # a low wide box in front
    mc, rp, _ = fits([cabinet, occluder], 0)
    assert mc.diagnostics["support_m"] > 0.4
    assert abs(mc.dimensions[1] - 1.0) < 0.08, mc.dimensions
    assert aabb_iou(mc, *cabinet) > 0.6
    assert aabb_iou(mc, *cabinet) > aabb_iou(rp, *cabinet) + 0.2  # ransac_pca keeps the visible half


def test_cup_on_a_table_is_not_pushed_through_it():
    table = (np.array([-0.6, 0.55, 3.5]), np.array([0.6, 0.6, 4.3]))  # a table top 0.7 m above the floor
    cup = (np.array([-0.05, 0.43, 3.8]), np.array([0.05, 0.55, 3.9]))
    mc, _, _ = fits([table, cup], 1)
    assert mc.diagnostics["support_m"] < 0.03, mc.diagnostics
    assert abs(mc.dimensions[1] - 0.12) < 0.03, mc.dimensions


def test_hidden_side_is_completed_by_symmetry():
    # A 2 m table (top and four legs) seen from above; a post in front hides its right end. The
    # visible part alone is no symmetric whole: mirrored about its own middle, the left legs would
    # stand where the camera sees the wall between the legs.
    top = (np.array([-1.0, 0.6, 4.0]), np.array([1.0, 0.65, 4.6]), 0)
    legs = [(np.array([x - 0.03, 0.65, z - 0.03]), np.array([x + 0.03, FLOOR_Y, z + 0.03]), 0)
            for x in (-0.95, 0.95) for z in (4.05, 4.55)]
    post = (np.array([0.45, -0.5, 3.0]), np.array([1.3, FLOOR_Y, 3.2]), 1)
    table_lo, table_hi = np.array([-1.0, 0.6, 4.0]), np.array([1.0, FLOOR_Y, 4.6])
    mc, rp, _ = fits([top, *legs, post], 0)
    assert mc.diagnostics["mirror_planes"] >= 1
    # L: most of the hidden end is back (the visible part spans 1.63 m); where exactly the plane lies
    # between "legs hidden behind the post" and "the most overlap" the view cannot say.
    assert abs(mc.dimensions[2] - 2.0) < 0.25 and mc.dimensions[2] > 1.75, mc.dimensions
    assert aabb_iou(mc, table_lo, table_hi) > max(0.7, aabb_iou(rp, table_lo, table_hi) + 0.05)


def test_classification_of_points_against_the_view():
    box = (np.array([-0.5, 0.3, 4.0]), np.array([0.5, FLOOR_Y, 4.6]))
    depth, idx = render([box])
    obj, mask, b = object_view(depth, idx, 0)
    ev = view_evidence(depth, K, b, mask, 2)
    X = np.array([[0.0, 0.8, 4.0],    # on its front face
                  [0.0, 0.8, 4.4],    # inside it, behind the front face
                  [0.0, 0.8, 3.5],    # in front of the face: the camera sees through it
                  [-1.5, 0.8, 4.0],   # beside it, in front of the wall: free space
                  [0.0, 0.8, 9.0]])   # behind the back wall
    codes = classify_points(X, ev, 0.03, 0.01, background_m=4.6)
    assert codes.tolist() == [SURFACE, HIDDEN, VIOLATION, VIOLATION, HIDDEN]
    occluded = classify_points(np.array([[1.5, 0.8, 9.0]]), ev, 0.03, 0.01, background_m=10.0)
    assert occluded.tolist() == [OCCLUDED]  # behind a surface nearer than the background bound
