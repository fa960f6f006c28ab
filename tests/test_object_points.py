"""Object points: mask erosion, box-only background removal, anchors, occlusion ratio."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.lifting import (
    ObjectPointsConfig,
    adaptive_erosion_radius,
    clean_points,
    erode_mask_adaptive,
    extract_object_points,
    mahalanobis_sq,
    sample_anchors,
)
from datagen.lifting.object_points import is_sparse_depth, window_median_depth

F = 150.0


def _K(w: int, h: int) -> np.ndarray:
    return np.array([[F, 0, (w - 1) / 2], [0, F, (h - 1) / 2], [0, 0, 1.0]])


def _rays(w: int, h: int) -> np.ndarray:
    K = _K(w, h)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1)


def _box_t(d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Ray parameter (= depth for z = 1 rays) of the first hit of an axis-aligned box, inf on a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = lo / d, hi / d
    tn = np.nanmax(np.minimum(t1, t2), axis=-1)
    tf = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((tf >= tn) & (tn > 0), tn, np.inf)


def _room(w: int = 160, h: int = 120, boxes=()) -> tuple[np.ndarray, list[np.ndarray]]:
    """Level camera 1.2 m above the floor, wall at z = 6 m; boxes (lo, hi) in the camera frame.
    Returns depth (h, w) m and each box's visible mask."""
    d = _rays(w, h)
    with np.errstate(divide="ignore"):
        t_floor = np.where(d[..., 1] > 0, 1.2 / d[..., 1], np.inf)
    ts = [np.full((h, w), 6.0), t_floor] + [_box_t(d, np.asarray(lo), np.asarray(hi)) for lo, hi in boxes]
    T = np.stack(ts)
    first = np.argmin(T, axis=0)
    return T.min(axis=0).astype(np.float32), [first == 2 + i for i in range(len(boxes))]


def _bbox(m: np.ndarray, pad: int = 0) -> np.ndarray:
    r, c = np.nonzero(m)
    return np.array([c.min() - pad, r.min() - pad, c.max() + pad, r.max() + pad], dtype=np.float64)


def _inside(P: np.ndarray, lo, hi, tol: float = 0.02) -> np.ndarray:
    return np.all((P >= np.asarray(lo) - tol) & (P <= np.asarray(hi) + tol), axis=1)


# ----------------------------------------------------------------------------- erosion


def test_erosion_is_adaptive_to_mask_size() -> None:
    cfg = ObjectPointsConfig()
    assert adaptive_erosion_radius(12 * 12, cfg) == 0  # small mask: untouched
    assert adaptive_erosion_radius(200 * 200, cfg) == cfg.erosion_max_px  # large: capped
    assert 0 < adaptive_erosion_radius(40 * 40, cfg) < cfg.erosion_max_px

    big = np.zeros((300, 300), bool)
    big[50:250, 50:250] = True
    e, r = erode_mask_adaptive(big, cfg)
    assert r == cfg.erosion_max_px
    assert e.sum() == (200 - 2 * r) ** 2

    small = np.zeros((40, 40), bool)
    small[10:22, 10:22] = True
    e, r = erode_mask_adaptive(small, cfg)
    assert r == 0 and np.array_equal(e, small)


def test_erosion_backs_off_for_thin_masks() -> None:
    """A long thin mask (a pole) has a large area, but full erosion would erase it: radius shrinks."""
    cfg = ObjectPointsConfig()
    thin = np.zeros((2000, 12), bool)
    thin[:, 3:9] = True  # 6 px wide, 12000 px: the area alone asks for the full radius
    e, r = erode_mask_adaptive(thin, cfg)
    assert adaptive_erosion_radius(thin.sum(), cfg) > r >= 1
    assert e.sum() >= cfg.erosion_min_keep * thin.sum()


def test_erosion_does_not_erode_at_the_image_border() -> None:
    cfg = ObjectPointsConfig()
    m = np.zeros((200, 200), bool)
    m[:150, :150] = True  # truncated object touching the top-left corner
    e, r = erode_mask_adaptive(m, cfg)
    assert r > 0 and e[0, 0] and not e[149, 149]


# ----------------------------------------------------------------------------- extraction


def test_mask_path_points_lie_on_the_object() -> None:
    lo, hi = [-0.4, 0.6, 3.3], [0.3, 1.2, 3.8]
    depth, (m,) = _room(boxes=[(lo, hi)])
    cfg = ObjectPointsConfig()
    obj = extract_object_points(depth, _K(160, 120), _bbox(m), m, [], cfg, np.random.default_rng(0))
    assert obj.source == "mask"
    assert _inside(obj.points, lo, hi).all()
    assert obj.anchors.shape == (cfg.n_anchors, 3)
    assert obj.points.shape[0] <= cfg.max_points
    assert obj.n_points >= obj.points.shape[0]
    assert obj.occlusion_ratio == 0.0


@pytest.mark.parametrize("with_gravity", [True, False])
def test_box_path_removes_wall_and_floor_behind(with_gravity: bool) -> None:
    """Box-only: the box around a box-shaped object holds the floor and the wall; points come from the object."""
    lo, hi = [-0.4, 0.6, 3.3], [0.3, 1.2, 3.8]
    depth, (m,) = _room(boxes=[(lo, hi)])
    rng = np.random.default_rng(0)
    depth = depth + rng.normal(0, 0.003, depth.shape).astype(np.float32)
    g = np.array([0.0, 1.0, 0.0]) if with_gravity else None
    obj = extract_object_points(depth, _K(160, 120), _bbox(m, pad=3), None, None, ObjectPointsConfig(), rng,
                                gravity=g)
    assert obj.source == "box"
    inside = _inside(obj.points, lo, hi, tol=0.04)
    assert inside.mean() > 0.97
    # And the object is covered: its front face and top both present, spanning the box.
    span = np.ptp(obj.points[inside], axis=0)
    assert span[0] > 0.6 and span[1] > 0.5


def test_box_path_with_known_floor_plane() -> None:
    lo, hi = [-0.2, 0.7, 3.2], [0.4, 1.2, 3.6]
    depth, (m,) = _room(boxes=[(lo, hi)])
    floor = (np.array([0.0, 1.0, 0.0]), 1.2)
    obj = extract_object_points(depth, _K(160, 120), _bbox(m, pad=3), None, None, ObjectPointsConfig(),
                                np.random.default_rng(1), floor=floor)
    assert _inside(obj.points, lo, hi, tol=0.04).mean() > 0.97


def test_too_few_points_raises() -> None:
    depth = np.zeros((50, 50), np.float32)
    with pytest.raises(ValueError, match="too few points"):
        extract_object_points(depth, _K(50, 50), np.array([10, 10, 30, 30.0]), None, None, ObjectPointsConfig(),
                              np.random.default_rng(0))


def test_extraction_is_deterministic_given_the_rng() -> None:
    lo, hi = [-0.4, 0.6, 3.3], [0.3, 1.2, 3.8]
    depth, (m,) = _room(w=320, h=240, boxes=[(lo, hi)])  # large enough to be subsampled
    K = _K(320, 240)
    a = extract_object_points(depth, K, _bbox(m), m, None, ObjectPointsConfig(), np.random.default_rng(9))
    b = extract_object_points(depth, K, _bbox(m), m, None, ObjectPointsConfig(), np.random.default_rng(9))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.anchors, b.anchors)


# ----------------------------------------------------------------------------- cleaning and anchors


def test_cleaning_drops_outliers_and_background_blob_keeps_object_parts() -> None:
    rng = np.random.default_rng(2)
    seat = rng.random((600, 3)) * [0.5, 0.05, 0.5] + [0, 0.5, 3.0]
    leg = rng.random((80, 3)) * [0.03, 0.4, 0.03] + [0, 0.55, 3.0]  # thin part touching the seat
    wall = rng.random((150, 3)) * [0.4, 0.4, 0.01] + [0, 0.2, 4.5]  # background seen through, 1.5 m behind
    stray = rng.random((15, 3)) * 3 + [0, 0, 1.0]  # flying pixels
    P = np.concatenate([seat, leg, wall, stray])
    keep = clean_points(P, ObjectPointsConfig(), np.random.default_rng(0))
    assert keep[:600].mean() > 0.95
    assert keep[600:680].mean() > 0.8
    assert keep[680:830].mean() < 0.05
    assert keep[830:].mean() < 0.3


def test_anchors_downweight_outliers() -> None:
    rng = np.random.default_rng(3)
    core = rng.normal(0, 0.1, (2000, 3)) + [0, 0, 3]
    out = rng.normal(0, 0.05, (100, 3)) + [0.6, 0, 3]  # ~6 sigma away: 4.8 % of the points
    P = np.concatenate([core, out])
    d2 = mahalanobis_sq(P)
    assert d2[2000:].mean() > 5 * d2[:2000].mean()
    A = sample_anchors(P, 256, 0.5, np.random.default_rng(0))
    assert A.shape == (256, 3)
    share_out = np.mean(A[:, 0] > 0.4)
    assert share_out < 0.01  # vs 4.8 % uniformly
    # With replacement when there are fewer points than anchors.
    B = sample_anchors(P[:100], 256, 0.5, np.random.default_rng(0))
    assert B.shape == (256, 3)
    # alpha = 0 is uniform sampling: outliers come back at their share.
    U = sample_anchors(P, 256, 0.0, np.random.default_rng(0))
    assert np.mean(U[:, 0] > 0.4) > 0.02


# ----------------------------------------------------------------------------- occlusion


def test_occlusion_ratio_two_objects() -> None:
    """Object A at 3 m; object B at 2 m in front covers its right part. ratio = covered / (visible + covered)."""
    w, h = 160, 120
    depth = np.full((h, w), 4.0, np.float32)
    a = np.zeros((h, w), bool)
    a[40:80, 40:100] = True  # A's full extent: 40 x 60 px
    b = np.zeros((h, w), bool)
    b[30:90, 85:120] = True  # B overlaps A's columns 85..99: 40 x 15 px hidden
    depth[a] = 3.0
    depth[b] = 2.0
    a_vis = a & ~b
    box_a = np.array([40, 40, 99, 79], dtype=np.float64)  # amodal box, as annotated
    cfg = ObjectPointsConfig()
    expect = (40 * 15) / (40 * 45 + 40 * 15)
    K = _K(w, h)
    with_masks = extract_object_points(depth, K, box_a, a_vis, [b], cfg, np.random.default_rng(0))
    assert with_masks.occlusion_ratio == pytest.approx(expect, abs=0.01)
    depth_only = extract_object_points(depth, K, box_a, a_vis, None, cfg, np.random.default_rng(0))
    assert depth_only.occlusion_ratio == pytest.approx(expect, abs=0.01)
    # B is in front of everything: nothing occludes it, A (behind) does not count.
    ob = extract_object_points(depth, K, _bbox(b), b, [a_vis], cfg, np.random.default_rng(0))
    assert ob.occlusion_ratio == 0.0
    # Box-only A: the nearer surface inside the box is found from depth alone.
    box_only = extract_object_points(depth, K, box_a, None, None, cfg, np.random.default_rng(0))
    assert box_only.source == "box"
    assert box_only.occlusion_ratio == pytest.approx(expect, abs=0.06)
    assert np.all(np.abs(box_only.points[:, 2] - 3.0) < 0.05)


# ----------------------------------------------------------------------------- denoising, box-side leaks


def test_window_median_removes_flying_pixels_and_noise() -> None:
    rng = np.random.default_rng(0)
    D = np.full((40, 40), 6.0)
    D[:, 18:22] = 5.0  # a 4 px wide pole 1 m in front of a wall
    truth = D.copy()
    noisy = D + rng.normal(0, 0.08, D.shape)  # Kinect-like noise at ~6 m
    # Flying pixels: a random mix of pole and wall on the pole's border columns.
    for c in (18, 21):
        a = rng.random(40)
        noisy[:, c] = a * 5.0 + (1 - a) * 6.0
    valid = np.ones_like(D, dtype=bool)
    rows, cols = np.nonzero(np.ones_like(D, dtype=bool))
    med = window_median_depth(noisy, valid, rows, cols, 2).reshape(D.shape)
    interior = (slice(2, -2), slice(2, -2))
    assert np.std((med - truth)[interior][:, [c for c in range(36) if not 14 <= c <= 19]]) < 0.04
    # A 3 x 3 window over the pole (its border columns all flying) keeps the pole's depth, not a mix.
    med1 = window_median_depth(noisy, valid, rows, cols, 1).reshape(D.shape)
    assert np.all(np.abs(med1[1:-1, 19:21] - 5.0) < 0.2)
    # No support in the window: NaN.
    assert np.isnan(window_median_depth(noisy, np.zeros_like(valid), rows[:3], cols[:3], 1)).all()


def test_denoising_thin_far_object_shortens_its_depth_extent() -> None:
    """A thin far object (bottle-like) under Kinect-like noise: the window median cuts the depth
    spread of its points, which otherwise reads as a long box along the view."""
    lo, hi = [-0.05, 0.2, 5.0], [0.05, 1.2, 5.1]
    depth, (m,) = _room(w=320, h=240, boxes=[(lo, hi)])
    rng = np.random.default_rng(3)
    noisy = (depth + rng.normal(0, 0.06, depth.shape)).astype(np.float32)
    K = _K(320, 240)
    K[0, 0] = K[1, 1] = 300.0
    spread = {}
    for r in (0, 2):
        cfg = ObjectPointsConfig(denoise_radius_px=r)
        obj = extract_object_points(noisy, K, _bbox(m), m, [], cfg, np.random.default_rng(0))
        spread[r] = float(np.quantile(obj.points[:, 2], 0.99) - np.quantile(obj.points[:, 2], 0.01))
    assert spread[2] < 0.5 * spread[0]


def test_denoising_leaves_clean_depth_alone() -> None:
    """Noise-free depth: the medians would only round the box's edges, so the points stay exact."""
    lo, hi = [-0.4, 0.6, 3.3], [0.3, 1.2, 3.8]
    depth, (m,) = _room(boxes=[(lo, hi)])
    a = extract_object_points(depth, _K(160, 120), _bbox(m), m, [], ObjectPointsConfig(), np.random.default_rng(0))
    b = extract_object_points(depth, _K(160, 120), _bbox(m), m, [], ObjectPointsConfig(denoise_radius_px=0),
                              np.random.default_rng(0))
    np.testing.assert_array_equal(a.points, b.points)


def test_box_path_prefers_the_object_over_a_nearer_occluder_crossing_the_box() -> None:
    """A bar in front covers the lower left of the object's box and goes on past its left side.
    The nearer bar used to win; it leaks across the box's side and does not span the box, the
    object does both, so the object's points are chosen."""
    obj_lo, obj_hi = [-0.5, 0.3, 4.0], [0.5, 1.2, 4.5]
    bar_lo, bar_hi = [-2.0, 0.5, 2.5], [0.25, 1.2, 2.7]
    depth, (m_obj, _m_bar) = _room(w=320, h=240, boxes=[(obj_lo, obj_hi), (bar_lo, bar_hi)])
    rng = np.random.default_rng(0)
    depth = (depth + rng.normal(0, 0.003, depth.shape)).astype(np.float32)
    K = _K(320, 240)
    g = np.array([0.0, 1.0, 0.0])
    obj = extract_object_points(depth, K, _bbox(m_obj), None, None, ObjectPointsConfig(), np.random.default_rng(0),
                                gravity=g, floor=(g, 1.2))
    assert _inside(obj.points, obj_lo, obj_hi, tol=0.05).mean() > 0.9
    no_leak = ObjectPointsConfig(leak_power=0.0, span_power=0.0, leak_max=1.0)
    old = extract_object_points(depth, K, _bbox(m_obj), None, None, no_leak, np.random.default_rng(0), gravity=g,
                                floor=(g, 1.2))
    assert _inside(old.points, obj_lo, obj_hi, tol=0.05).mean() < 0.5  # the cue is what decides


def test_leak_is_averaged_over_the_sides_a_region_touches() -> None:
    """An object whose top side runs on into a box standing on it (1 of 4 sides) leaks 0.25; an
    occluder entering from the left, touching only that side, leaks fully; pooled cell counts
    would have called the object 0.8 leaky (its long top side dominates)."""
    from datagen.lifting.object_points import _side_mean_leak

    # rows: top, bottom, left, right; columns: region 0 (none), object, occluder
    tot = np.array([[0, 160, 0], [0, 10, 0], [0, 8, 12], [0, 8, 0]], dtype=float)
    hits = np.array([[0, 155, 0], [0, 0, 0], [0, 0, 12], [0, 0, 0]], dtype=float)
    leak = _side_mean_leak(hits, tot)
    assert leak[0] == 0.0
    assert leak[1] == pytest.approx((155 / 160) / 4)
    assert leak[2] == 1.0
    assert hits[:, 1].sum() / tot[:, 1].sum() > 0.8


def test_box_path_does_not_take_the_wall_seen_between_a_tables_legs() -> None:
    """A table (top and four legs) 1 m in front of a wall: half of its box is the wall seen under
    the top, large and central. That region touches no side of the box and everything around it
    is nearer, so it is a hole and may not be chosen; without the rule it wins."""
    w = h = 160
    top = ([-0.6, 0.2, 3.0], [0.6, 0.24, 3.4])
    legs = [([x0, 0.24, z0], [x0 + 0.08, 1.2, z0 + 0.08]) for x0 in (-0.6, 0.52) for z0 in (3.0, 3.32)]
    d = _rays(w, h)
    with np.errstate(divide="ignore"):
        t_floor = np.where(d[..., 1] > 0, 1.2 / d[..., 1], np.inf)
    parts = [_box_t(d, np.asarray(lo), np.asarray(hi)) for lo, hi in [top, *legs]]
    T = np.stack([np.full((h, w), 4.0), t_floor, *parts])
    depth = T.min(axis=0) + np.random.default_rng(0).normal(0, 0.003, (h, w))
    box = _bbox(np.argmin(T, axis=0) >= 2)
    g = np.array([0.0, 1.0, 0.0])
    args = (depth.astype(np.float32), _K(w, h), box, None, None)
    obj = extract_object_points(*args, ObjectPointsConfig(), np.random.default_rng(0), gravity=g, floor=(g, 1.2))
    assert _inside(obj.points, [-0.6, 0.2, 3.0], [0.6, 1.2, 3.4], tol=0.05).mean() > 0.95
    off = extract_object_points(*args, ObjectPointsConfig(exclude_holes=False), np.random.default_rng(0), gravity=g,
                                floor=(g, 1.2))
    assert _inside(off.points, [-0.6, 0.2, 3.0], [0.6, 1.2, 3.4], tol=0.05).mean() < 0.1


def test_box_path_leaves_a_nearer_annotated_object_inside_the_box_to_its_own_box() -> None:
    """A panel 2 m in front of a cabinet covers the middle of the cabinet's box without touching
    its sides; the nearer panel used to win. It is annotated too, and its cells lie inside its own
    box, which claims them: the cabinet's points are chosen."""
    cab = ([-0.8, -0.6, 4.5], [0.8, 1.2, 5.0])
    panel = ([-0.3, 0.0, 2.5], [0.3, 0.6, 2.6])
    depth, (m_cab, m_panel) = _room(w=320, h=240, boxes=[cab, panel])
    depth = (depth + np.random.default_rng(0).normal(0, 0.003, depth.shape)).astype(np.float32)
    g = np.array([0.0, 1.0, 0.0])
    args = (depth, _K(320, 240), _bbox(m_cab), None, None, ObjectPointsConfig())
    obj = extract_object_points(*args, np.random.default_rng(0), gravity=g, floor=(g, 1.2),
                                other_boxes=[_bbox(m_panel)])
    assert _inside(obj.points, *cab, tol=0.05).mean() > 0.95
    blind = extract_object_points(*args, np.random.default_rng(0), gravity=g, floor=(g, 1.2))
    assert _inside(blind.points, *cab, tol=0.05).mean() < 0.1


def test_box_path_segments_again_when_the_chosen_regions_leak() -> None:
    """A far chair (seat, thin back post, legs) 0.3 m in front of a wall at 7 m: at that depth the
    step threshold (~0.37 m) does not cut the post's top or the rear legs from the wall, so object
    and wall are one region, mostly wall, which runs on outside the box on most sides. Segmenting
    again with half the thresholds separates them and the choice lands on the chair; without the
    second pass most points are wall."""
    w, h, f = 320, 240, 600.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1)
    parts = [([-0.3, 0.72, 6.2], [0.3, 0.77, 6.7]), ([-0.06, -0.2, 6.64], [0.06, 0.72, 6.7])]
    parts += [([x, 0.77, z], [x + 0.04, 1.2, z + 0.04]) for x in (-0.3, 0.26) for z in (6.2, 6.66)]
    with np.errstate(divide="ignore"):
        t_floor = np.where(d[..., 1] > 0, 1.2 / d[..., 1], np.inf)
    T = np.stack([np.full((h, w), 7.0), t_floor] + [_box_t(d, np.asarray(lo), np.asarray(hi)) for lo, hi in parts])
    depth = (T.min(axis=0) + np.random.default_rng(0).normal(0, 0.01, (h, w))).astype(np.float32)
    box = _bbox(np.argmin(T, axis=0) >= 2)
    g = np.array([0.0, 1.0, 0.0])
    chair = ([-0.3, -0.2, 6.2], [0.3, 1.2, 6.7])

    def chair_share(cfg: ObjectPointsConfig) -> float:
        obj = extract_object_points(depth, K, box, None, None, cfg, np.random.default_rng(0), gravity=g,
                                    floor=(g, 1.2))
        return float(_inside(obj.points, *chair, tol=0.08).mean())

    assert chair_share(ObjectPointsConfig()) > 0.9
    assert chair_share(ObjectPointsConfig(resegment_edge_scale=1.0)) < 0.3


# ----------------------------------------------------------------------------- sparse (LiDAR) box path


def _lidar_frame(objects: list[tuple[str, float, float, float, tuple[float, float, float]]], seed: int = 0):
    """A KITTI-like frame: a level camera 1.65 m above a street (f = 720 px, 1242 x 375) and the
    lidar preset's spinning LiDAR. objects: (category, world x, y, yaw, (L, W, H)). Returns
    (camera, depth (H, W) m as written to a uint16 mm PNG, ground truths)."""
    from datagen.synth.annotate import annotate
    from datagen.synth.presets import LIDAR_PRESET, StreetLayout
    from datagen.synth.scene import Camera, PlacedObject, Scene, camera_rotation
    from datagen.synth.shapes import build_object
    from datagen.synth.street import STREET_CATEGORY_BY_NAME, sample_street
    from datagen.synth.writer import depth_to_mm, render_with_sensor

    rng = np.random.default_rng(seed)
    K = np.array([[720.0, 0, 609.5], [0, 720.0, 172.5], [0, 0, 1]])
    cam = Camera(K, camera_rotation(0.0, 0.5, 0.0), np.array([0.0, 0.0, 1.65]), 1242, 375, 0.5, 0.0, 0.0)
    scene = Scene(cam, sample_street(rng, StreetLayout(n_clutter=(0, 0))))
    for name, x, y, yaw, size in objects:
        spec = STREET_CATEGORY_BY_NAME[name]
        mesh = build_object(spec, np.array(size), rng)
        scene.objects.append(PlacedObject(spec, mesh, np.array([x, y, 0.0]), yaw, "street"))
    rendered, depth = render_with_sensor(scene, LIDAR_PRESET, True, True, np.random.default_rng(seed + 1),
                                         np.random.default_rng(seed + 2))
    depth = depth_to_mm(depth).astype(np.float32) / 1000.0
    truths, _ = annotate(scene, rendered, depth, 50)
    return cam, depth, truths


@pytest.fixture(scope="module")
def lidar_frame():
    # The two cases: a car 34 m ahead seen from behind (~70-80 returns) and a pedestrian at 8 m.
    return _lidar_frame([("car", 0.0, 34.0, np.pi / 2, (4.2, 1.7, 1.5)),
                         ("pedestrian", -2.5, 8.0, 0.3, (0.7, 0.6, 1.75))])


def _box_only(cam, depth, truths, t, cfg=None):
    others = [np.array(o.bbox2D_tight) for o in truths if o is not t]
    g = cam.gravity_cam
    return extract_object_points(depth, cam.K, np.array(t.bbox2D_tight), None, None, cfg or ObjectPointsConfig(),
                                 np.random.default_rng(0), gravity=g, floor=(g, 1.65), other_boxes=others)


def _in_gt_box(P: np.ndarray, t, grow: float) -> np.ndarray:
    local = (P - t.center_cam) @ t.R_cam  # box frame: x spans L, y spans H, z spans W
    return np.all(np.abs(local) <= np.asarray(t.dimensions)[[2, 1, 0]] / 2 + grow, axis=1)


def test_sparse_depth_far_car_gets_every_return_and_a_box_near_its_gt(lidar_frame) -> None:
    from datagen.geometry.iou import iou_3d
    from datagen.lifting import RansacPcaConfig, fit_ransac_pca
    from datagen.lifting.prior_fit import fit_prior_box
    from datagen.lifting.prior_fit_config import PriorFitConfig
    from datagen.priors.table import builtin_prior_rows

    cam, depth, truths = lidar_frame
    assert np.mean(depth > 0) < 0.06
    car = next(t for t in truths if t.category == "car")
    assert 33.0 < car.center_cam[2] < 35.0 and 60 <= car.lidar_pts <= 110
    pts = _box_only(cam, depth, truths, car)
    assert pts.source == "box_sparse"
    # Every return on the car (the strided grid kept a handful, or none), and nothing else: no
    # road, no building behind.
    assert pts.points.shape[0] >= 0.85 * car.lidar_pts
    assert _in_gt_box(pts.points, car, 0.15).all()
    g = cam.gravity_cam
    prior = next(r for r in builtin_prior_rows() if r.category_id == "car").model_dump()
    fits = {
        "ransac_pca": fit_ransac_pca(pts, g, RansacPcaConfig(), np.random.default_rng(0), floor=(g, 1.65)),
        "prior_fit": fit_prior_box(pts, g, prior, cam.K, np.array(car.bbox2D_tight), PriorFitConfig(),
                                   np.random.default_rng(0), floor=(g, 1.65), depth_m=depth),
    }
    iou = {k: float(iou_3d(f.center[None], f.dimensions[None], f.R[None], car.center_cam[None],
                           car.dimensions[None], car.R_cam[None])[0]) for k, f in fits.items()}
    # Seen from behind, the points show one face: the prior completes the length.
    assert iou["prior_fit"] >= 0.6, iou
    assert np.linalg.norm(fits["prior_fit"].center - car.center_cam) < 0.5
    # The geometric fit keeps the visible face where it is: lateral and height within 0.2 m.
    assert np.all(np.abs(fits["ransac_pca"].center[:2] - car.center_cam[:2]) < 0.2), fits["ransac_pca"].center


def test_sparse_depth_near_pedestrian_keeps_its_returns(lidar_frame) -> None:
    cam, depth, truths = lidar_frame
    ped = next(t for t in truths if t.category == "pedestrian")
    assert ped.lidar_pts >= 300
    pts = _box_only(cam, depth, truths, ped)
    assert pts.points.shape[0] >= 0.7 * ped.lidar_pts  # the ground band takes the feet
    assert _in_gt_box(pts.points, ped, 0.1).mean() > 0.98
    # The dense path's grid would be used if the map were not recognised as sparse.
    with pytest.raises(ValueError, match="too few points"):
        _box_only(cam, depth, truths, ped, ObjectPointsConfig(sparse_max_valid_share=0.0))


@pytest.mark.parametrize("max_returns", [20000, 300])
def test_sparse_path_on_scan_rows_removes_floor_and_wall(max_returns: int) -> None:
    """The sparse path on a synthetic scan (every 4th row, every 2nd column) of the room: the
    object's returns, not the floor's or the wall's, also when the returns are capped."""
    lo, hi = [-0.4, 0.6, 3.3], [0.3, 1.2, 3.8]
    depth, (m,) = _room(boxes=[(lo, hi)])
    scan = np.zeros_like(depth)
    scan[::4, ::2] = depth[::4, ::2]
    cfg = ObjectPointsConfig(sparse_max_returns=max_returns)
    assert is_sparse_depth(scan, cfg) and not is_sparse_depth(depth, cfg)
    obj = extract_object_points(scan, _K(160, 120), _bbox(m, pad=3), None, None, cfg, np.random.default_rng(0),
                                gravity=np.array([0.0, 1.0, 0.0]))
    assert obj.source == "box_sparse"
    assert _inside(obj.points, lo, hi, tol=0.04).all()
    n_obj = int((m & (scan > 0)).sum())
    assert obj.points.shape[0] >= (0.8 if max_returns > 1000 else 0.5) * n_obj


def test_box_path_keeps_a_lamps_thin_pole_with_its_shade() -> None:
    """Issue 21 (a lamp, a shade on a thin pole, scored 0): a floor lamp 2 m away, 1 m in front of a
    wall that fills most of its box; the pole (2.5 cm, ~2.5 px) is narrower than the denoising
    window. The window median gave the pole the wall's depth and a depth step dropped the cells on
    both of its sides, so the shade lost its link to the base and the shade alone (0.3 m) was
    chosen. The band median (thin_min_support) keeps the pole's depth; with edge_far_side_only
    the step drops only the cells behind it and the points span shade, pole and base (1.5 m).
    Either rule alone is not enough here, so both are opt-in (each cost on the eval preset's
    box-only set, see docs/indoor.md) and the defaults give the shade alone."""
    w, h, f = 160, 266, 200.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1)
    parts = [([-0.15, 1.17, 1.9], [0.15, 1.2, 2.2]),  # base
             ([-0.0125, -0.05, 2.0375], [0.0125, 1.17, 2.0625]),  # pole
             ([-0.2, -0.3, 1.85], [0.2, 0.0, 2.25])]  # shade
    with np.errstate(divide="ignore"):
        t_floor = np.where(d[..., 1] > 0, 1.2 / d[..., 1], np.inf)
    T = np.stack([np.full((h, w), 3.0), t_floor, *[_box_t(d, np.asarray(lo), np.asarray(hi)) for lo, hi in parts]])
    depth = (T.min(axis=0) + np.random.default_rng(0).normal(0, 0.01, (h, w))).astype(np.float32)
    box = _bbox(np.argmin(T, axis=0) >= 2)
    g = np.array([0.0, 1.0, 0.0])
    lamp_lo, lamp_hi = [-0.2, -0.3, 1.85], [0.2, 1.2, 2.25]

    def span(cfg: ObjectPointsConfig) -> float:
        P = extract_object_points(depth, K, box, None, None, cfg, np.random.default_rng(0), gravity=g,
                                  floor=(g, 1.2)).points
        assert _inside(P, lamp_lo, lamp_hi, tol=0.05).mean() > 0.95
        return float(np.quantile(P[:, 1], 0.98) - np.quantile(P[:, 1], 0.02))

    assert span(ObjectPointsConfig(edge_far_side_only=True, thin_min_support=5)) > 1.3  # the opt-in pair
    assert span(ObjectPointsConfig()) < 0.5  # the defaults: neither rule
    assert span(ObjectPointsConfig(thin_min_support=5)) < 0.5  # the band median alone
    assert span(ObjectPointsConfig(edge_far_side_only=True)) < 0.5  # the far-side rule alone
