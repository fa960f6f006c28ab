"""Tests for datagen.geometry.camera: projection, back-projection, projected boxes, resizing."""

from __future__ import annotations

import numpy as np
from scipy.spatial import HalfspaceIntersection
from scipy.spatial.transform import Rotation

from datagen.geometry import (
    backproject_depth,
    box_corners,
    clip_boxes_xyxy,
    default_intrinsics,
    project_boxes,
    project_points,
    rot_y,
    scale_boxes_xyxy,
    scale_intrinsics,
)

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480


def test_project_points_values_and_broadcast() -> None:
    p = np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0]])
    uv = project_points(p, K)
    np.testing.assert_allclose(uv, [[319.5, 239.5], [569.5, 114.5]])
    # Per-point intrinsics broadcast with the points.
    Ks = np.stack([K, scale_intrinsics(K, 0.5, 0.5)])
    uv2 = project_points(p, Ks)
    np.testing.assert_allclose(uv2[0], uv[0])
    np.testing.assert_allclose(uv2[1], project_points(p[1], Ks[1]))
    assert project_points(np.zeros((2, 5, 3)) + [0, 0, 1], K).shape == (2, 5, 2)


def test_backproject_round_trip_and_skips() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 10.0, size=(H, W)).astype(np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    depth[2, 2] = np.inf
    Ks = K.copy()
    Ks[0, 1] = 3.0  # skew is handled
    pts, pix = backproject_depth(depth, Ks)
    assert pts.shape == (H * W - 3, 3) and pix.shape == (H * W - 3, 2)
    assert pix.dtype == np.int64
    np.testing.assert_allclose(project_points(pts, Ks), pix, atol=1e-6)
    np.testing.assert_allclose(pts[:, 2], depth[pix[:, 1], pix[:, 0]], rtol=1e-6)
    # Row-major order: pixel (col 1, row 0) comes first because (0, 0) has no depth.
    np.testing.assert_array_equal(pix[0], [1, 0])

    mask = np.zeros((H, W), bool)
    mask[100:110, 200:220] = True
    pts_m, pix_m = backproject_depth(depth, K, mask=mask, stride=2)
    assert pts_m.shape[0] == 5 * 10
    assert np.all(pix_m % 2 == 0)
    assert np.all((pix_m[:, 0] >= 200) & (pix_m[:, 0] < 220) & (pix_m[:, 1] >= 100) & (pix_m[:, 1] < 110))


def test_project_boxes_inside_image() -> None:
    center = np.array([[0.2, 0.1, 5.0]])
    dims = np.array([[0.5, 0.8, 1.2]])
    R = rot_y(np.array([0.4]))
    out = project_boxes(center, dims, R, K, (W, H))
    uv = project_points(box_corners(center, dims, R), K)[0]
    np.testing.assert_allclose(out.unclipped_xyxy[0], [*uv.min(0), *uv.max(0)])
    np.testing.assert_allclose(out.clipped_xyxy, out.unclipped_xyxy)
    assert out.outside_fraction[0] == 0.0
    assert not out.behind_camera[0]
    assert out.visible[0]


def test_project_boxes_outside_fraction_by_hand() -> None:
    # A camera-facing unit square face at z = 1 projects to a 500 px wide square: with K's
    # centre moved to x = 0, half of it lies left of the image.
    Kc = K.copy()
    Kc[0, 2] = 0.0
    center = np.array([[0.0, 0.0, 1.0 + 1e-9]])
    dims = np.array([[1e-9, 1.0, 1.0]])  # W (depth along local z) ~ 0: a flat square
    out = project_boxes(center, dims, np.eye(3)[None], Kc, (W, H))
    np.testing.assert_allclose(out.unclipped_xyxy[0], [-250.0, -10.5, 250.0, 489.5], atol=1e-5)
    np.testing.assert_allclose(out.clipped_xyxy[0], [0.0, 0.0, 250.0, 479.0], atol=1e-5)
    expected = 1.0 - (250.0 * 479.0) / (500.0 * 500.0)
    np.testing.assert_allclose(out.outside_fraction[0], expected, atol=1e-6)


def test_project_boxes_behind_and_near_plane() -> None:
    near = 0.05
    center = np.array([[0.0, 0.0, -3.0], [0.3, 0.2, 0.5], [0.0, 0.0, 30.0], [50.0, 0.0, 5.0]])
    dims = np.array([[1.0, 1.0, 1.0], [1.0, 1.5, 4.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    R = np.stack([np.eye(3), Rotation.from_euler("xyz", [0.3, 1.1, -0.2]).as_matrix(), np.eye(3), np.eye(3)])
    out = project_boxes(center, dims, R, K, (W, H), near=near)
    np.testing.assert_array_equal(out.behind_camera, [True, False, False, False])
    assert np.all(np.isnan(out.unclipped_xyxy[0])) and np.all(np.isnan(out.clipped_xyxy[0]))
    assert out.outside_fraction[0] == 1.0
    # Far off to the right: projected, but misses the image.
    assert np.all(np.isfinite(out.unclipped_xyxy[3])) and not out.visible[3]
    assert out.outside_fraction[3] == 1.0
    # Partly behind the camera: finite, and equal to the bounding box of densely sampled surface
    # points of the cuboid in front of the near plane.
    box = out.unclipped_xyxy[1]
    assert np.all(np.isfinite(box))
    corners = box_corners(center[1], dims[1], R[1])
    assert corners[:, 2].min() < 0 < corners[:, 2].max()
    g = np.linspace(0.0, 1.0, 201)
    u, v = np.meshgrid(g, g)
    uvw = []
    for axis in range(3):
        for side in (0.0, 1.0):
            cols = [u.ravel(), v.ravel()]
            cols.insert(axis, np.full(u.size, side))
            uvw.append(np.stack(cols, -1))
    unit = np.concatenate(uvw)
    ext = dims[1][[2, 1, 0]]
    pts = (unit - 0.5) * ext @ R[1].T + center[1]
    pts = pts[pts[:, 2] >= near]
    pix = project_points(pts, K)
    sampled = np.array([*pix.min(0), *pix.max(0)])
    assert np.all(sampled[:2] >= box[:2] - 1e-6) and np.all(sampled[2:] <= box[2:] + 1e-6)
    # Exact reference: vertices of cuboid ∩ {z >= near} from scipy's half-space intersection.
    axes = R[1].T  # rows: local axes
    half = 0.5 * ext
    normals = np.concatenate([axes, -axes, [[0.0, 0.0, -1.0]]])
    offsets = np.concatenate([axes @ center[1] + half, -(axes @ center[1]) + half, [-near]])
    inner = center[1] + axes[0] * half[0] * 0.9 * np.sign(axes[0, 2])  # a point in front of near
    assert inner[2] > near
    verts = HalfspaceIntersection(np.c_[normals, -offsets], inner).intersections
    pv = project_points(verts, K)
    np.testing.assert_allclose(box, [*pv.min(0), *pv.max(0)], rtol=1e-9, atol=1e-6)


def test_project_boxes_per_box_K_and_size_match_loop() -> None:
    rng = np.random.default_rng(1)
    n = 20
    center = rng.normal(size=(n, 3)) * [2, 1, 1] + [0, 0, 4]
    dims = rng.uniform(0.2, 2.0, (n, 3))
    R = Rotation.random(n, random_state=2).as_matrix()
    Ks = np.stack([scale_intrinsics(K, s, s) for s in rng.uniform(0.5, 2.0, n)])
    sizes = rng.integers(200, 800, (n, 2))
    out = project_boxes(center, dims, R, Ks, sizes)
    for i in range(n):
        one = project_boxes(center[i : i + 1], dims[i : i + 1], R[i : i + 1], Ks[i], tuple(sizes[i]))
        np.testing.assert_allclose(out.unclipped_xyxy[i], one.unclipped_xyxy[0])
        np.testing.assert_allclose(out.clipped_xyxy[i], one.clipped_xyxy[0])
        np.testing.assert_allclose(out.outside_fraction[i], one.outside_fraction[0])
    assert np.all((out.outside_fraction >= 0) & (out.outside_fraction <= 1))
    # Without an image size nothing is clipped and the fraction is unknown.
    free = project_boxes(center, dims, R, Ks, None)
    np.testing.assert_allclose(free.clipped_xyxy, out.unclipped_xyxy)
    assert np.all(np.isnan(free.outside_fraction))


def test_clip_boxes_convention() -> None:
    b = np.array([[-10.0, -5.0, 700.0, 100.0], [650.0, 0.0, 700.0, 10.0]])
    c = clip_boxes_xyxy(b, (W, H))
    np.testing.assert_allclose(c[0], [0.0, 0.0, W - 1.0, 100.0])
    assert np.all(np.isnan(c[1]))


def test_scale_intrinsics_pixel_centres() -> None:
    # Doubling the resolution: pixel centre 0 -> 0.5, centre w-1 -> 2w-1.5, edges -0.5 -> -0.5.
    K2 = scale_intrinsics(K, 2.0, 2.0)
    np.testing.assert_allclose(K2[:2, 2], [(319.5 + 0.5) * 2 - 0.5, (239.5 + 0.5) * 2 - 0.5])
    np.testing.assert_allclose(K2[0, 0], 1000.0)
    # A centred principal point stays centred.
    np.testing.assert_allclose(K2[:2, 2], default_intrinsics(2 * W, 2 * H)[:2, 2])
    # Projection with the scaled K equals scaling the projected pixels.
    rng = np.random.default_rng(3)
    p = rng.normal(size=(50, 3)) + [0, 0, 5]
    sx, sy = 0.37, 1.9
    uv = project_points(p, K)
    uv_s = project_points(p, scale_intrinsics(K, sx, sy))
    np.testing.assert_allclose(uv_s, (uv + 0.5) * [sx, sy] - 0.5)
    boxes = np.concatenate([uv[:25], uv[25:]], -1)
    np.testing.assert_allclose(
        scale_boxes_xyxy(boxes, sx, sy), np.concatenate([uv_s[:25], uv_s[25:]], -1), atol=1e-9
    )
    # Round trip and batched K with per-image scales.
    np.testing.assert_allclose(scale_intrinsics(scale_intrinsics(K, sx, sy), 1 / sx, 1 / sy), K)
    Kb = scale_intrinsics(np.stack([K, K]), np.array([1.0, sx]), np.array([1.0, sy]))
    np.testing.assert_allclose(Kb[1], scale_intrinsics(K, sx, sy))
    np.testing.assert_allclose(Kb[0], K)
    # Whole-image box in edge coordinates maps exactly.
    np.testing.assert_allclose(
        scale_boxes_xyxy([-0.5, -0.5, W - 0.5, H - 0.5], 0.5, 0.25), [-0.5, -0.5, W / 2 - 0.5, H / 4 - 0.5]
    )


def test_default_intrinsics() -> None:
    Kd = default_intrinsics(640, 480)
    np.testing.assert_allclose(Kd, [[640, 0, 319.5], [0, 640, 239.5], [0, 0, 1]])
    assert default_intrinsics(300, 1000)[0, 0] == 1000


def test_corners_to_xyxy_matches_project_boxes_in_front_and_is_nan_behind():
    from datagen.geometry.boxes import box_corners, rot_y
    from datagen.geometry.camera import corners_to_xyxy, project_boxes

    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    center = np.array([[0.3, 0.1, 4.0], [0.0, 0.0, 0.2]])
    dims = np.array([[1.0, 0.8, 1.5], [1.0, 1.0, 1.0]])
    R = rot_y(np.array([0.4, 0.0]))
    got = corners_to_xyxy(box_corners(center, dims, R), K)
    np.testing.assert_allclose(got[0], project_boxes(center[:1], dims[:1], R[:1], K, None).unclipped_xyxy[0])
    assert np.all(np.isnan(got[1]))  # a corner nearer than 5 cm
