"""Translation refinement on crafted scenes with known ground truth.

A scene is a GT box seen by a pinhole camera: its visible faces sampled with noise (the "depth
map" points), 256 of them as anchors, and the GT's projected 2D box as the annotation.
"""

from __future__ import annotations

import numpy as np
import pytest

from datagen.geometry.boxes import local_extents, rot_y
from datagen.geometry.camera import project_boxes
from datagen.geometry.iou import iou_3d
from datagen.lifting.refine_config import RotateConfig, TranslateConfig
from datagen.lifting.translate import (
    _box_clouds,
    _grid_terms,
    _prepare,
    _projected_xyxy,
    box_fit_loss,
    box_fit_loss_terms,
    height_scaled_center,
    optimize_translation,
    percentile_depth_scale,
)

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
IMG = (640, 480)


def visible_surface_points(
    center: np.ndarray, dims: np.ndarray, R: np.ndarray, n: int, noise_m: float, rng: np.random.Generator
) -> np.ndarray:
    """n points (n, 3) m spread by area over the box faces that face the camera, plus noise."""
    h = 0.5 * local_extents(dims)
    cam = -(center @ R)
    faces = [(k, np.sign(cam[k])) for k in range(3) if abs(cam[k]) > h[k]]
    areas = np.array([4.0 * np.prod(np.delete(h, k)) for k, _ in faces])
    counts = rng.multinomial(n, areas / areas.sum())
    q = []
    for (k, s), m in zip(faces, counts, strict=True):
        f = rng.uniform(-1.0, 1.0, (m, 3)) * h
        f[:, k] = s * h[k]
        q.append(f)
    p = np.concatenate(q) @ R.T + center
    return p + rng.normal(0.0, noise_m, p.shape)


def make_scene(
    seed: int = 0,
    center: tuple[float, float, float] = (0.3, 0.4, 5.0),
    dims: tuple[float, float, float] = (0.8, 1.0, 1.6),
    yaw_deg: float = 30.0,
    n_points: int = 2000,
    noise_m: float = 0.01,
) -> dict:
    rng = np.random.default_rng(seed)
    c, d, R = np.array(center, float), np.array(dims, float), rot_y(np.deg2rad(yaw_deg))
    pts = visible_surface_points(c, d, R, n_points, noise_m, rng)
    anchors = pts[rng.choice(len(pts), 256, replace=False)]
    box2d = project_boxes(c[None], d[None], R[None], K, IMG).clipped_xyxy[0]
    return {"center": c, "dims": d, "R": R, "points": pts, "anchors": anchors, "box2d": box2d, "rng": rng}


def perturbed_start(s: dict, frac: float, seed: int) -> np.ndarray:
    """GT centre moved by up to +-frac of the extent along each box axis."""
    u = np.random.default_rng(seed).uniform(-frac, frac, 3)
    return s["center"] + s["R"] @ (u * local_extents(s["dims"]))


def box_iou3d(c: np.ndarray, s: dict) -> float:
    return float(iou_3d(c[None], s["dims"][None], s["R"][None], s["center"][None], s["dims"][None], s["R"][None])[0])


@pytest.mark.parametrize("seed", range(6))
def test_recovers_centre_from_30_percent_perturbation(seed: int) -> None:
    s = make_scene(seed, yaw_deg=15.0 + 25.0 * seed, center=(0.3 - 0.1 * seed, 0.4, 4.0 + 0.5 * seed))
    c0 = perturbed_start(s, 0.3, 100 + seed)
    r = optimize_translation(c0, s["dims"], s["R"], s["anchors"], s["points"], s["box2d"], K, IMG, TranslateConfig())
    assert r.method == "optimised"
    assert np.linalg.norm(r.center - s["center"]) < 0.05
    assert box_iou3d(r.center, s) > 0.8
    assert r.loss_after < r.loss_before
    assert r.iou2d > 0.9
    assert r.diagnostics["percentile_factor"] == 1.0  # a geometric start does not trigger it


def test_grid_losses_are_one_vectorised_call_equal_to_single_evaluations() -> None:
    s = make_scene(3)
    cfg = TranslateConfig()
    c0 = perturbed_start(s, 0.2, 7)
    args = _prepare(s["dims"], s["R"], s["anchors"], s["points"], s["box2d"], K, cfg)
    local = _box_clouds(args[2], args[3], args[1], cfg)
    grid_u, grid = _grid_terms(c0, np.linspace(-1.0, 1.0, cfg.grid_steps), args, local, cfg, IMG)
    assert grid_u.shape == (125, 3) and grid["loss"].shape == (125,)
    centers = c0 + (grid_u * 0.5 * local_extents(s["dims"])) @ s["R"].T
    batch = box_fit_loss(centers, s["dims"], s["R"], s["anchors"], s["points"], s["box2d"], K, cfg, IMG)
    scene = (s["anchors"], s["points"], s["box2d"], K, cfg, IMG)
    one = [box_fit_loss(c[None], s["dims"], s["R"], *scene) for c in centers]
    loop = np.concatenate(one)
    assert batch.shape == (125,)
    np.testing.assert_allclose(batch, loop, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grid["loss"], loop, rtol=0, atol=1e-12)
    # Per-centre rotations give the same numbers as one shared rotation.
    per_R = box_fit_loss(
        centers, s["dims"], np.broadcast_to(s["R"], (125, 3, 3)), s["anchors"], s["points"], s["box2d"], K, cfg, IMG
    )
    np.testing.assert_allclose(per_R, loop, rtol=0, atol=1e-12)
    assert len(np.unique(np.round(batch, 9))) > 100  # the grid really varies


def test_loss_terms_at_gt_and_empty_inputs() -> None:
    s = make_scene(1, noise_m=0.0)
    cfg = TranslateConfig()
    t = box_fit_loss_terms(s["center"][None], s["dims"], s["R"], s["anchors"], s["points"], s["box2d"], K, cfg, IMG)
    assert t["l_in"][0] == 0.0 and t["l_tight"][0] == 0.0
    assert t["l2d"][0] == pytest.approx(0.0, abs=1e-12) and t["iou2d"][0] == pytest.approx(1.0)
    empty = np.zeros((0, 3))
    far = s["center"][None] + np.array([[0.0, 0.0, 1.0]])
    t = box_fit_loss_terms(far, s["dims"], s["R"], empty, empty, s["box2d"], K, cfg, IMG)
    assert t["l_in"][0] == 0.0 and t["l_tight"][0] == 0.0 and t["l2d"][0] > 0.0
    behind = np.array([[0.0, 0.0, -3.0]])
    t = box_fit_loss_terms(behind, s["dims"], s["R"], s["anchors"], s["points"], s["box2d"], K, cfg, IMG)
    assert t["l2d"][0] == 2.0 and t["iou2d"][0] == 0.0 and np.isfinite(t["loss"][0])


def test_fast_projection_matches_project_boxes() -> None:
    rng = np.random.default_rng(0)
    dims, R = np.array([0.8, 1.0, 1.6]), rot_y(0.7)
    centers = np.column_stack([rng.uniform(-2, 2, 40), rng.uniform(-1, 1, 40), rng.uniform(0.5, 8, 40)])
    for size in (IMG, None):
        ref = project_boxes(centers, np.broadcast_to(dims, (40, 3)), np.broadcast_to(R, (40, 3, 3)), K, size)
        np.testing.assert_allclose(_projected_xyxy(centers, dims, R, K, size, 0.05), ref.clipped_xyxy, atol=1e-9)


def test_adaptive_switch_picks_height_scaling_when_points_mislead() -> None:
    """Depth map at half the true scale: the points pull the box close, its projection is ~2x
    too large (IoU ~ 0.25 < 0.4), and the switch falls back to the height-scaled box."""
    s = make_scene(4)
    pts, anchors = 0.5 * s["points"], 0.5 * s["anchors"]
    c0 = 0.5 * s["center"]  # where a fit to those points would put the box
    cfg = TranslateConfig()
    r = optimize_translation(c0, s["dims"], s["R"], anchors, pts, s["box2d"], K, IMG, cfg)
    assert r.diagnostics["iou2d_optimised"] < 0.4
    assert r.method == "height_scaled"
    assert r.iou2d > 0.9
    assert np.linalg.norm(r.center - s["center"]) < 0.1
    low = cfg.model_copy(update={"switch_iou": 0.1})
    off = optimize_translation(c0, s["dims"], s["R"], anchors, pts, s["box2d"], K, IMG, low)
    assert off.method == "optimised" and off.iou2d < 0.4


def test_height_scaling_moves_a_too_large_box_away() -> None:
    s = make_scene(2)
    cfg = TranslateConfig()
    for f in (0.5, 1.6):
        c, factor = height_scaled_center(f * s["center"], s["dims"], s["R"], s["box2d"], K, cfg, IMG)
        assert factor == pytest.approx(1.0 / f, rel=0.02)  # too close (large) -> away, and back
        assert np.linalg.norm(c - s["center"]) < 0.05
    one = cfg.model_copy(update={"height_scale_iters": 1})
    c1, _ = height_scaled_center(0.5 * s["center"], s["dims"], s["R"], s["box2d"], K, one, IMG)
    assert c1[2] > 0.5 * s["center"][2]  # a single pass already goes the right way


def test_tightness_buffer_decides_whether_points_overrule_the_2d_box() -> None:
    """Points 5 cm behind the true surface (a depth map biased deep): with the paper's 0.1 m
    tightness buffer they sit inside the slack and the 2D box keeps the GT depth; with no buffer
    the box is pulled back towards them."""
    s = make_scene(5, noise_m=0.0)
    shift = lambda p: p * (1.0 + 0.05 / np.linalg.norm(p, axis=1, keepdims=True))  # noqa: E731
    pts, anchors = shift(s["points"]), shift(s["anchors"])
    c0 = perturbed_start(s, 0.1, 3)
    paper = TranslateConfig()
    tight = paper.model_copy(update={"tightness_buffer_m": 0.0})
    r_paper = optimize_translation(c0, s["dims"], s["R"], anchors, pts, s["box2d"], K, IMG, paper)
    r_tight = optimize_translation(c0, s["dims"], s["R"], anchors, pts, s["box2d"], K, IMG, tight)
    assert np.linalg.norm(r_paper.center - s["center"]) < 0.01
    assert r_tight.center[2] - s["center"][2] > 0.03


def test_inclusion_buffer_decides_whether_anchors_pull_the_box_forward() -> None:
    """Points 5 cm in front of the true surface: beyond the 0.02 m inclusion buffer the anchors
    drag the box towards the camera; with a 0.1 m buffer the 2D box keeps the GT depth."""
    s = make_scene(5, noise_m=0.0)
    shift = lambda p: p * (1.0 - 0.05 / np.linalg.norm(p, axis=1, keepdims=True))  # noqa: E731
    pts, anchors = shift(s["points"]), shift(s["anchors"])
    c0 = perturbed_start(s, 0.1, 3)
    paper = TranslateConfig()
    loose = paper.model_copy(update={"inclusion_buffer_m": 0.1})
    r_paper = optimize_translation(c0, s["dims"], s["R"], anchors, pts, s["box2d"], K, IMG, paper)
    r_loose = optimize_translation(c0, s["dims"], s["R"], anchors, pts, s["box2d"], K, IMG, loose)
    assert np.linalg.norm(r_loose.center - s["center"]) < 0.01
    assert s["center"][2] - r_paper.center[2] > 0.015


def test_percentile_scaling_rescues_a_candidate_at_the_wrong_depth() -> None:
    s = make_scene(0)
    cfg = TranslateConfig()
    c0 = 1.6 * s["center"]  # a model candidate 60% too deep, far outside the grid window
    k, z_pts, z_box = percentile_depth_scale(c0, s["dims"], s["R"], s["points"], cfg)
    assert k < 1.0 and z_box > 1.2 * z_pts
    r = optimize_translation(c0, s["dims"], s["R"], s["anchors"], s["points"], s["box2d"], K, IMG, cfg)
    assert r.method == "percentile_scaled"
    assert np.linalg.norm(r.center - s["center"]) < 0.05
    assert percentile_depth_scale(s["center"], s["dims"], s["R"], s["points"], cfg)[0] == 1.0
    off = cfg.model_copy(update={"percentile_scaling": False, "adaptive_switch": False})
    r_off = optimize_translation(c0, s["dims"], s["R"], s["anchors"], s["points"], s["box2d"], K, IMG, off)
    assert r_off.method == "optimised" and np.linalg.norm(r_off.center - s["center"]) > 0.5


@pytest.mark.parametrize("model", [TranslateConfig, RotateConfig])
def test_every_config_field_is_described(model: type) -> None:
    for name, f in model.model_fields.items():
        assert f.description, name


def test_faces_to_cloud_tightness_keeps_an_open_shelf_where_points_to_faces_pulls_it_back() -> None:
    """A shelf seen from the front: its frame on the front face, most points on its boards, which
    run from the front to the back. Measuring points against the visible faces counts the boards'
    depth as misfit and pulls the box back onto them; measuring the faces against the cloud's
    extremes keeps the GT centre."""
    rng = np.random.default_rng(4)
    c, d, R = np.array([0.2, 0.3, 4.0]), np.array([0.4, 1.0, 1.2]), rot_y(0.0)
    h = 0.5 * local_extents(d)
    front = rng.uniform(-1, 1, (300, 3)) * h
    front[:, 2] = -h[2]
    back = rng.uniform(-1, 1, (700, 3)) * h
    back[:, 1] = rng.choice([-0.25, 0.1, 0.45], 700)  # three boards (y down, box coordinates)
    pts = np.concatenate([front, back]) @ R.T + c + rng.normal(0.0, 0.003, (1000, 3))
    anchors = pts[rng.choice(len(pts), 256, replace=False)]
    box2d = project_boxes(c[None], d[None], R[None], K, IMG).clipped_xyxy[0]
    any_gain = TranslateConfig(min_improvement=0.0)  # the loss's optimum itself, not the acceptance rule
    faces = optimize_translation(c, d, R, anchors, pts, box2d, K, IMG, any_gain)
    points = optimize_translation(c, d, R, anchors, pts, box2d, K, IMG,
                                  any_gain.model_copy(update={"tightness": "points_to_faces"}))
    assert np.linalg.norm(faces.center - c) < 0.01
    assert points.center[2] - c[2] > 0.02


def test_small_gains_keep_the_input_centre() -> None:
    """A box 3 % too small at the GT centre: the optimum slides it closer to fill the 2D box, a
    gain below min_improvement, so the GT centre stays; with min_improvement 0 it moves."""
    s = make_scene(2)
    small = 0.97 * s["dims"]
    keep = optimize_translation(s["center"], small, s["R"], s["anchors"], s["points"], s["box2d"], K, IMG,
                                TranslateConfig())
    move = optimize_translation(s["center"], small, s["R"], s["anchors"], s["points"], s["box2d"], K, IMG,
                                TranslateConfig(min_improvement=0.0))
    assert keep.method == "kept" and np.array_equal(keep.center, s["center"])
    assert move.method == "optimised" and s["center"][2] - move.center[2] > 0.05
    assert keep.loss_before - move.loss_after < 0.03


def test_a_round_object_is_compared_through_its_cylinder_outline() -> None:
    """A can's 2D box is its cylinder's silhouette, narrower than its box's projection at a 45°
    yaw: the cylinder outline matches it at the GT (the cuboid's IoU is ~0.7), the optimum stays
    there, and the rotation does not search a yaw that changes nothing."""
    from datagen.geometry.boxes import cylinder_rim_points
    from datagen.geometry.camera import corners_to_xyxy
    from datagen.lifting.rotate import optimize_rotation

    rng = np.random.default_rng(6)
    c, d, R = np.array([0.3, 0.5, 3.0]), np.array([0.4, 0.6, 0.4]), rot_y(np.deg2rad(45.0))
    a = np.arctan2(-c[2], -c[0]) + rng.uniform(-0.5 * np.pi, 0.5 * np.pi, 800)  # the near half
    pts = np.column_stack([c[0] + 0.2 * np.cos(a), c[1] + rng.uniform(-0.3, 0.3, 800), c[2] + 0.2 * np.sin(a)])
    anchors = pts[:256]
    box2d = corners_to_xyxy(cylinder_rim_points(c, d, R, 64), K)  # the silhouette's bounds
    any_gain = TranslateConfig(min_improvement=0.0)
    cyl = optimize_translation(c, d, R, anchors, pts, box2d, K, IMG, any_gain, "cylinder")
    cub = optimize_translation(c, d, R, anchors, pts, box2d, K, IMG, any_gain, "cuboid")
    assert np.linalg.norm(cyl.center - c) < 0.01
    assert cyl.iou2d > 0.97 and cub.iou2d < 0.75
    rot = optimize_rotation(c, d, R @ rot_y(0.3), anchors, pts, box2d, K, np.array([0.0, 1.0, 0.0]), RotateConfig(),
                            TranslateConfig(), IMG, "cylinder")
    assert rot.yaw_delta_deg == 0.0 and not rot.improved
