"""Gravity alignment and yaw refinement on crafted scenes with known ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.geometry.boxes import box_corners, canonicalize, rot_y
from datagen.geometry.camera import project_boxes
from datagen.geometry.gravity import gravity_from_roll_pitch, upright_rotation, yaw_about_gravity
from datagen.lifting.refine_config import RotateConfig, TranslateConfig
from datagen.lifting.rotate import align_to_gravity, optimize_rotation
from datagen.lifting.translate import optimize_translation
from tests.test_translate import IMG, K, perturbed_start, visible_surface_points

G_LEVEL = np.array([0.0, 1.0, 0.0])


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle between two box rotations, up to the 180° turn about H that gives the same cuboid."""
    ang = [np.arccos(np.clip((np.trace(Ra.T @ Rb @ F) - 1.0) / 2.0, -1.0, 1.0)) for F in (np.eye(3), rot_y(np.pi))]
    return float(np.rad2deg(min(ang)))


def same_cuboid(c: np.ndarray, d1: np.ndarray, R1: np.ndarray, d2: np.ndarray, R2: np.ndarray) -> bool:
    a, b = box_corners(c, d1, R1), box_corners(c, d2, R2)
    return bool(np.allclose(np.sort(a, axis=0), np.sort(b, axis=0), atol=1e-9))


def upright_scene(seed: int, yaw_deg: float, gravity: np.ndarray) -> dict:
    rng = np.random.default_rng(seed)
    c, d = np.array([0.2, 0.5, 4.5]), np.array([0.7, 0.9, 1.8])
    R = upright_rotation(gravity, np.deg2rad(yaw_deg))
    pts = visible_surface_points(c, d, R, 2000, 0.01, rng)
    box2d = project_boxes(c[None], d[None], R[None], K, IMG).clipped_xyxy[0]
    return {"center": c, "dims": d, "R": R, "points": pts, "anchors": pts[rng.choice(2000, 256, replace=False)],
            "box2d": box2d, "g": gravity}


def test_align_to_gravity_makes_h_exactly_parallel_on_a_tilted_box() -> None:
    g = gravity_from_roll_pitch(np.deg2rad(4.0), np.deg2rad(12.0))
    dims = np.array([0.6, 1.2, 2.0])
    tilt = Rotation.from_rotvec(np.deg2rad(9.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    R = tilt @ upright_rotation(g, np.deg2rad(35.0))
    d, Ra = align_to_gravity(dims, R, g)
    np.testing.assert_allclose(Ra[:, 1], g, atol=1e-12)
    np.testing.assert_allclose(Ra.T @ Ra, np.eye(3), atol=1e-12)
    assert np.linalg.det(Ra) == pytest.approx(1.0)
    np.testing.assert_allclose(d, dims)  # H stays H; W <= L already
    assert abs(np.rad2deg(yaw_about_gravity(Ra, g)) - 35.0) < 3.0  # heading kept, up to the tilt
    cd, cR = canonicalize(d, Ra)
    np.testing.assert_array_equal(cd, d)
    np.testing.assert_allclose(cR, Ra)


def test_align_to_gravity_stands_a_lying_box_up_and_canonicalises() -> None:
    """A box whose L axis (local x) points along gravity: L becomes H, W <= L, yaw in [0, pi)."""
    dims = np.array([0.5, 0.8, 2.0])  # W, H, L
    R = rot_y(np.deg2rad(20.0)) @ Rotation.from_euler("z", 88.0, degrees=True).as_matrix()
    d, Ra = align_to_gravity(dims, R, G_LEVEL)
    np.testing.assert_allclose(Ra[:, 1], G_LEVEL, atol=1e-12)
    np.testing.assert_allclose(d, [0.5, 2.0, 0.8])
    assert d[0] <= d[2]
    yaw = np.arctan2(-Ra[2, 0], Ra[0, 0])
    assert 0.0 <= yaw < np.pi
    # An already upright box only gets canonicalised: the same cuboid.
    d2, R2 = align_to_gravity(np.array([2.0, 1.0, 0.5]), rot_y(-2.5), G_LEVEL)
    assert d2[0] <= d2[2]
    assert same_cuboid(np.zeros(3), np.array([2.0, 1.0, 0.5]), rot_y(-2.5), d2, R2)


@pytest.mark.parametrize("err_deg", [10.0, -10.0, 7.0])
def test_yaw_refinement_fixes_a_yaw_error(err_deg: float) -> None:
    g = gravity_from_roll_pitch(np.deg2rad(-3.0), np.deg2rad(8.0))
    s = upright_scene(1, 40.0, g)
    R0 = s["R"] @ rot_y(np.deg2rad(err_deg))
    r = optimize_rotation(s["center"], s["dims"], R0, s["anchors"], s["points"], s["box2d"], K, g, RotateConfig(),
                          TranslateConfig(), IMG)
    assert r.improved
    assert r.yaw_delta_deg == pytest.approx(-err_deg, abs=1.0)
    _, R_gt = canonicalize(s["dims"], s["R"])
    assert rotation_error_deg(r.R, R_gt) < 1.0
    assert r.loss_after < r.loss_before
    np.testing.assert_allclose(r.R[:, 1], g, atol=1e-12)
    assert np.linalg.norm(r.center - s["center"]) < 0.05


def test_yaw_refinement_refuses_changes_that_do_not_improve() -> None:
    g = G_LEVEL
    s = upright_scene(2, 65.0, g)
    args = (s["anchors"], s["points"], s["box2d"], K, g)
    r = optimize_rotation(s["center"], s["dims"], s["R"], *args, RotateConfig(), TranslateConfig(), IMG)
    assert not r.improved and r.yaw_delta_deg == 0.0
    assert r.loss_after == r.loss_before
    np.testing.assert_array_equal(r.center, s["center"])
    assert same_cuboid(s["center"], s["dims"], s["R"], r.dimensions, r.R)
    # A real 10° error, but a demanded improvement larger than any loss can give: refused.
    R0 = s["R"] @ rot_y(np.deg2rad(10.0))
    strict = RotateConfig(min_improvement=10.0)
    r = optimize_rotation(s["center"], s["dims"], R0, *args, strict, TranslateConfig(), IMG)
    assert not r.improved and r.yaw_delta_deg == 0.0
    assert same_cuboid(s["center"], s["dims"], R0, r.dimensions, r.R)


def test_translate_then_rotate_recovers_centre_and_yaw() -> None:
    s = upright_scene(3, 120.0, G_LEVEL)
    tc, rc = TranslateConfig(), RotateConfig()
    R0 = s["R"] @ rot_y(np.deg2rad(-9.0))
    c0 = perturbed_start(s, 0.25, 11)
    t = optimize_translation(c0, s["dims"], R0, s["anchors"], s["points"], s["box2d"], K, IMG, tc)
    r = optimize_rotation(t.center, s["dims"], R0, s["anchors"], s["points"], s["box2d"], K, G_LEVEL, rc, tc, IMG)
    assert r.improved
    _, R_gt = canonicalize(s["dims"], s["R"])
    assert rotation_error_deg(r.R, R_gt) < 1.5
    assert np.linalg.norm(r.center - s["center"]) < 0.05
