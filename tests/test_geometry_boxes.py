"""Tests for datagen.geometry.boxes: corner order, 10-D and corner round trips, canonical form."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.geometry import (
    Box3D,
    box_corners,
    canonicalize,
    corners_to_box,
    cylinder_rim_points,
    from_10d,
    matrix_to_quat,
    quat_to_matrix,
    rot_y,
    to_10d,
    yaw_of,
)


def _random_boxes(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    center = rng.normal(size=(n, 3)) + np.array([0.0, 0.0, 5.0])
    dims = rng.uniform(0.1, 3.0, size=(n, 3))
    R = Rotation.random(n, random_state=seed).as_matrix()
    return center, dims, R


def _same_point_set(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> bool:
    d = np.linalg.norm(a[..., :, None, :] - b[..., None, :, :], axis=-1)
    return bool(np.all(d.min(axis=-1) < atol) and np.all(d.min(axis=-2) < atol))


def test_corner_order_follows_local_axes() -> None:
    center, dims, R = _random_boxes(16)
    c = box_corners(center, dims, R)
    W, H, L = dims[:, 0], dims[:, 1], dims[:, 2]
    np.testing.assert_allclose(c[:, 1] - c[:, 0], L[:, None] * R[:, :, 0], atol=1e-12)
    np.testing.assert_allclose(c[:, 3] - c[:, 0], H[:, None] * R[:, :, 1], atol=1e-12)
    np.testing.assert_allclose(c[:, 4] - c[:, 0], W[:, None] * R[:, :, 2], atol=1e-12)
    np.testing.assert_allclose(c.mean(axis=1), center, atol=1e-12)
    # Corner 6 is the unit-box (1, 1, 1) corner: opposite corner 0 through the centre.
    np.testing.assert_allclose(c[:, 6] + c[:, 0], 2 * center, atol=1e-12)


def test_corner_values_axis_aligned() -> None:
    c = box_corners(np.zeros(3), np.array([2.0, 4.0, 6.0]), np.eye(3))  # W, H, L
    np.testing.assert_allclose(c[0], [-3.0, -2.0, -1.0])
    np.testing.assert_allclose(c[6], [3.0, 2.0, 1.0])
    np.testing.assert_allclose(c[1], [3.0, -2.0, -1.0])


def test_rot_y_and_yaw_of_agree() -> None:
    yaw = np.linspace(-np.pi + 1e-6, np.pi, 37)
    np.testing.assert_allclose(yaw_of(rot_y(yaw)), yaw, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot_y(yaw)), 1.0)


def test_10d_round_trip() -> None:
    center, dims, R = _random_boxes(64, seed=1)
    v = to_10d(center, dims, R)
    assert v.shape == (64, 10)
    assert np.all(v[:, 6] >= 0)
    np.testing.assert_allclose(np.linalg.norm(v[:, 6:], axis=-1), 1.0)
    c2, d2, R2 = from_10d(v)
    np.testing.assert_allclose(c2, center)
    np.testing.assert_allclose(d2, dims)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R[0])), R[0], atol=1e-12)
    # Single-box and identity forms.
    np.testing.assert_allclose(matrix_to_quat(np.eye(3)), [1.0, 0.0, 0.0, 0.0])


def test_corners_to_box_round_trip() -> None:
    center, dims, R = _random_boxes(64, seed=2)
    c2, d2, R2 = corners_to_box(box_corners(center, dims, R))
    np.testing.assert_allclose(c2, center, atol=1e-12)
    np.testing.assert_allclose(d2, dims, atol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    # Noisy corners still give a proper rotation.
    noisy = box_corners(center, dims, R) + np.random.default_rng(0).normal(scale=1e-3, size=(64, 8, 3))
    _, _, R3 = corners_to_box(noisy)
    np.testing.assert_allclose(R3 @ np.swapaxes(R3, -1, -2), np.broadcast_to(np.eye(3), R3.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R3), 1.0)


def test_canonicalize_properties() -> None:
    center, dims, R = _random_boxes(256, seed=3)
    d2, R2 = canonicalize(dims, R)
    assert np.all(d2[:, 0] <= d2[:, 2])
    yaw = yaw_of(R2)
    assert np.all((yaw >= 0) & (yaw < np.pi))
    np.testing.assert_allclose(np.linalg.det(R2), 1.0)
    # Same cuboid: the corner sets agree (the corner order may change).
    assert _same_point_set(box_corners(center, dims, R), box_corners(center, d2, R2))
    # Idempotent.
    d3, R3 = canonicalize(d2, R2)
    np.testing.assert_array_equal(d3, d2)
    np.testing.assert_allclose(R3, R2, atol=0)
    # The inputs are not modified.
    d_orig, R_orig = dims.copy(), R.copy()
    canonicalize(dims, R)
    np.testing.assert_array_equal(dims, d_orig)
    np.testing.assert_array_equal(R, R_orig)


def test_canonicalize_batch_equals_single() -> None:
    _, dims, R = _random_boxes(32, seed=4)
    db, Rb = canonicalize(dims, R)
    for i in range(32):
        ds, Rs = canonicalize(dims[i], R[i])
        assert ds.shape == (3,) and Rs.shape == (3, 3)
        np.testing.assert_allclose(ds, db[i])
        np.testing.assert_allclose(Rs, Rb[i], atol=1e-15)
    # Extra leading dims.
    d4, R4 = canonicalize(dims.reshape(4, 8, 3), R.reshape(4, 8, 3, 3))
    np.testing.assert_allclose(d4.reshape(32, 3), db)
    np.testing.assert_allclose(R4.reshape(32, 3, 3), Rb)


@pytest.mark.parametrize("yaw", [0.0, np.pi, -np.pi, -1e-15, np.pi - 1e-15, np.pi / 2, -np.pi / 2, 3.0])
def test_canonicalize_upright_edge_yaws(yaw: float) -> None:
    dims = np.array([2.0, 1.0, 3.0])
    d2, R2 = canonicalize(dims, rot_y(yaw))
    y = float(yaw_of(R2))
    # Yaws within rounding of 0 or pi are canonicalised to ~0 (possibly -1e-16).
    assert -1e-12 <= y < np.pi - 1e-12
    assert abs(y - (yaw % np.pi)) < 1e-12 or abs(yaw % np.pi - np.pi) < 1e-12
    d3, R3 = canonicalize(d2, R2)
    np.testing.assert_array_equal(R3, R2)
    # Upright boxes stay upright and a cuboid is symmetric under 180° about its height axis.
    np.testing.assert_allclose(R2[:, 1], [0.0, 1.0, 0.0], atol=1e-12)
    assert _same_point_set(box_corners(np.zeros(3), dims, rot_y(yaw)), box_corners(np.zeros(3), d2, R2))


def test_canonicalize_swaps_width_and_length() -> None:
    dims = np.array([3.0, 1.0, 2.0])  # W > L
    d2, R2 = canonicalize(dims, rot_y(0.3))
    np.testing.assert_allclose(d2, [2.0, 1.0, 3.0])
    assert _same_point_set(box_corners(np.zeros(3), dims, rot_y(0.3)), box_corners(np.zeros(3), d2, R2))
    # The length now lies along what was the width axis.
    assert abs(abs(R2[:, 0] @ rot_y(0.3)[:, 2]) - 1.0) < 1e-12


def test_box3d_helpers() -> None:
    b = Box3D.from_lists([0, 0, 5], [3.0, 1.0, 2.0], np.eye(3).ravel().tolist())
    c = b.canonical()
    assert c.dimensions[0] <= c.dimensions[2]
    assert _same_point_set(b.corners(), c.corners())
    np.testing.assert_allclose(b.to_10d(), [0, 0, 5, 3, 1, 2, 1, 0, 0, 0])
    row = b.as_row()
    assert row["R_cam"] == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def test_cylinder_rims_lie_on_the_inscribed_ellipses_of_the_top_and_bottom_faces() -> None:
    center, dims, R = _random_boxes(5, seed=3)
    rims = cylinder_rim_points(center, dims, R, n=12)
    assert rims.shape == (5, 24, 3)
    local = np.einsum("gij,gkj->gki", R.transpose(0, 2, 1), rims - center[:, None, :])  # box coordinates
    L, H, W = dims[:, 2], dims[:, 1], dims[:, 0]
    np.testing.assert_allclose(np.abs(local[..., 1]), np.broadcast_to(0.5 * H[:, None], (5, 24)), atol=1e-9)
    ellipse = (local[..., 0] / (0.5 * L[:, None])) ** 2 + (local[..., 2] / (0.5 * W[:, None])) ** 2
    np.testing.assert_allclose(ellipse, 1.0, atol=1e-9)
    # Inside the box, and it touches each side face once: the same axis-aligned extent.
    corners = box_corners(center, dims, R)
    lc = np.einsum("gij,gkj->gki", R.transpose(0, 2, 1), corners - center[:, None, :])
    np.testing.assert_allclose(np.abs(local).max(1), np.abs(lc).max(1), atol=1e-9)
