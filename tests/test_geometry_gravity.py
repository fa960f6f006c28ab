"""Tests for datagen.geometry.gravity: roll/pitch, aligned frame, upright boxes, RANSAC floor."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.geometry import (
    fit_ground_plane_ransac,
    gravity_aligned_frame,
    gravity_from_roll_pitch,
    roll_pitch_from_gravity,
    rot_y,
    upright_rotation,
    yaw_about_gravity,
    yaw_of,
)


def test_roll_pitch_conventions() -> None:
    np.testing.assert_allclose(gravity_from_roll_pitch(0.0, 0.0), [0.0, 1.0, 0.0])
    # Looking down: gravity has a forward component.
    g = gravity_from_roll_pitch(0.0, 0.3)
    assert g[2] > 0 and g[0] == 0
    # Positive roll: the scene appears rotated clockwise, gravity points to the lower left.
    g = gravity_from_roll_pitch(0.2, 0.0)
    assert g[0] < 0 and g[1] > 0 and g[2] == 0
    # It is Rz(roll) Rx(pitch) applied to the level down vector.
    r, p = 0.25, -0.4
    R = Rotation.from_euler("z", r).as_matrix() @ Rotation.from_euler("x", p).as_matrix()
    np.testing.assert_allclose(gravity_from_roll_pitch(r, p), R @ [0.0, 1.0, 0.0], atol=1e-15)


def test_roll_pitch_round_trip() -> None:
    rng = np.random.default_rng(0)
    roll = rng.uniform(-np.pi + 1e-3, np.pi, 500)
    pitch = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, 500)
    g = gravity_from_roll_pitch(roll, pitch)
    assert g.shape == (500, 3)
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0)
    r2, p2 = roll_pitch_from_gravity(g)
    np.testing.assert_allclose(r2, roll, atol=1e-10)
    np.testing.assert_allclose(p2, pitch, atol=1e-10)
    # Unnormalised input is fine.
    r3, p3 = roll_pitch_from_gravity(3.0 * g[0])
    np.testing.assert_allclose([r3, p3], [roll[0], pitch[0]], atol=1e-10)


def test_gravity_aligned_frame() -> None:
    np.testing.assert_allclose(gravity_aligned_frame(np.array([0.0, 1.0, 0.0])), np.eye(3), atol=1e-15)
    rng = np.random.default_rng(1)
    g = gravity_from_roll_pitch(rng.uniform(-0.5, 0.5, 100), rng.uniform(-1.2, 1.2, 100))
    Rw = gravity_aligned_frame(g)
    np.testing.assert_allclose(Rw @ np.swapaxes(Rw, -1, -2), np.broadcast_to(np.eye(3), Rw.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rw), 1.0)
    # Gravity maps to world y (down).
    np.testing.assert_allclose(np.einsum("nij,nj->ni", Rw, g), np.tile([0.0, 1.0, 0.0], (100, 1)), atol=1e-12)
    # The camera's forward axis maps into the world y-z plane with a positive z: yaw is measured
    # relative to the camera heading.
    fwd = Rw[:, :, 2]
    np.testing.assert_allclose(fwd[:, 0], 0.0, atol=1e-12)
    assert np.all(fwd[:, 2] > 0)
    # Pure pitch: a rotation about the camera's x axis.
    Rp = gravity_aligned_frame(gravity_from_roll_pitch(0.0, 0.4))
    np.testing.assert_allclose(Rp[0], [1.0, 0.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_gravity_aligned_frame_straight_down_or_up(pitch: float) -> None:
    g = gravity_from_roll_pitch(0.0, pitch)
    Rw = gravity_aligned_frame(g)
    np.testing.assert_allclose(Rw @ Rw.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(Rw @ g, [0.0, 1.0, 0.0], atol=1e-12)
    # The heading agrees with that of a camera pitched slightly less (continuity).
    near = gravity_aligned_frame(gravity_from_roll_pitch(0.0, pitch * (1 - 1e-4)))
    np.testing.assert_allclose(Rw, near, atol=1e-3)


def test_upright_rotation() -> None:
    yaw = np.linspace(-3.0, 3.0, 13)
    down = np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(upright_rotation(down, yaw), rot_y(yaw), atol=1e-15)
    np.testing.assert_allclose(yaw_of(upright_rotation(down, yaw)), yaw, atol=1e-12)
    rng = np.random.default_rng(2)
    g = gravity_from_roll_pitch(rng.uniform(-0.5, 0.5, 13), rng.uniform(-1.0, 1.0, 13))
    R = upright_rotation(g, yaw)
    np.testing.assert_allclose(R[:, :, 1], g, atol=1e-12)  # local y = gravity
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(yaw_about_gravity(R, g), yaw, atol=1e-12)
    # One gravity, many yaws.
    assert upright_rotation(g[0], yaw).shape == (13, 3, 3)


def _synthetic_scene(seed: int, g: np.ndarray, height: float) -> np.ndarray:
    """Camera-frame points: a floor plane g . x = height with noise, walls, a table and clutter."""
    rng = np.random.default_rng(seed)
    Rw = gravity_aligned_frame(g)  # world -> cam is Rw.T
    floor = np.c_[rng.uniform(-4, 4, 6000), np.full(6000, height), rng.uniform(0.5, 8, 6000)]
    floor[:, 1] += rng.normal(scale=0.005, size=6000)
    wall = np.c_[np.full(2500, 3.0), rng.uniform(-1.0, height, 2500), rng.uniform(0.5, 8, 2500)]
    back = np.c_[rng.uniform(-4, 4, 2500), rng.uniform(-1.0, height, 2500), np.full(2500, 8.0)]
    table = np.c_[rng.uniform(-1, 1, 1500), np.full(1500, height - 0.75), rng.uniform(2, 4, 1500)]
    clutter = rng.uniform([-4, -1.0, 0.5], [4, height, 8], (2000, 3))
    world = np.concatenate([floor, wall, back, table, clutter])
    return world @ Rw  # rows: Rw.T @ p


def test_fit_ground_plane_ransac_synthetic_floor() -> None:
    g = gravity_from_roll_pitch(0.08, 0.35)
    pts = _synthetic_scene(0, g, height=1.4)
    pts = np.concatenate([pts, [[np.nan, 0, 0]]])  # non-finite rows are ignored
    n, offset, count = fit_ground_plane_ransac(pts, rng=np.random.default_rng(0))
    angle = np.degrees(np.arccos(np.clip(n @ g, -1, 1)))
    assert angle < 0.5, angle
    assert abs(offset - 1.4) < 0.02
    assert 5500 <= count <= 6500
    np.testing.assert_allclose(np.linalg.norm(n), 1.0)
    # Deterministic given the rng (or seed).
    n2, o2, c2 = fit_ground_plane_ransac(pts, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(n, n2)
    assert (o2, c2) == (offset, count)
    n3, _, _ = fit_ground_plane_ransac(pts, rng=7)
    assert np.degrees(np.arccos(np.clip(n3 @ g, -1, 1))) < 0.5


def test_fit_ground_plane_ransac_respects_angle_limit() -> None:
    # Only a wall (normal along x) in view: no plane within 30° of down.
    rng = np.random.default_rng(3)
    wall = np.c_[np.full(3000, 2.0), rng.uniform(-1, 1.5, 3000), rng.uniform(1, 6, 3000)]
    n, offset, count = fit_ground_plane_ransac(wall, rng=0)
    assert np.isnan(offset) and count == 0
    np.testing.assert_allclose(n, [0.0, 1.0, 0.0])
    assert fit_ground_plane_ransac(np.zeros((2, 3)))[2] == 0


def test_fit_ground_plane_ransac_prefers_the_lowest_surface() -> None:
    # A bed top (0.5 m above the floor) fills most of the view; a strip of floor shows around it.
    # The top has more inliers; with max_below_share the floor under it wins.
    rng = np.random.default_rng(5)
    top = np.c_[rng.uniform(-1.0, 1.0, 5000), np.full(5000, 1.4 - 0.5), rng.uniform(2.0, 4.0, 5000)]
    floor = np.c_[rng.uniform(-2.0, 2.0, 1500), np.full(1500, 1.4), rng.uniform(1.0, 1.9, 1500)]
    pts = np.concatenate([top, floor]) + rng.normal(0.0, 0.005, (6500, 3))
    _, off_top, _ = fit_ground_plane_ransac(pts, rng=0)
    assert abs(off_top - 0.9) < 0.02  # most inliers: the top
    n, off, count = fit_ground_plane_ransac(pts, rng=0, max_below_share=0.02)
    assert abs(off - 1.4) < 0.02 and n[1] > 0.999
    assert 1300 <= count <= 1600
