"""Gravity in the camera frame: roll/pitch, the gravity-aligned frame, upright boxes, floor fit.

Conventions (ARCHITECTURE.md): camera frame x right, y down, z forward, metres. Gravity ``g`` is a
unit vector in the camera frame pointing down; a level camera has g = (0, 1, 0).

Roll and pitch (radians) describe the camera's attitude relative to gravity:

- pitch > 0: the camera looks down (its forward axis dips below the horizon), so g_z > 0;
- roll > 0: the image content appears rotated clockwise by ``roll`` (the horizon's right end is
  lower than its left end; the camera itself is rolled counter-clockwise as seen from behind
  it), so gravity points to the image's lower left and g_x < 0.

Explicitly, g = Rz(roll) @ Rx(pitch) @ (0, 1, 0) = (-sin r cos p, cos r cos p, sin p), with Rx,
Rz the right-handed rotations about the camera's x and z axes.

The gravity-aligned frame ("world" here) has y = g (down), z = the camera's forward axis projected
onto the horizontal plane, x = y × z (right). An upright box's yaw is measured about its y axis in
that frame, the same way ``yaw_of`` measures it in the camera frame, so a level camera has
world = camera.
"""

from __future__ import annotations

import numpy as np

from datagen.geometry.boxes import rot_y, yaw_of

__all__ = [
    "fit_ground_plane_ransac",
    "gravity_aligned_frame",
    "gravity_from_roll_pitch",
    "roll_pitch_from_gravity",
    "upright_rotation",
    "yaw_about_gravity",
]


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def gravity_from_roll_pitch(roll_rad: float | np.ndarray, pitch_rad: float | np.ndarray) -> np.ndarray:
    """Down vector in the camera frame from roll and pitch (see module docstring).

    roll_rad (...), pitch_rad (...) radians, broadcasting -> g (..., 3), unit length.
    """
    r = np.asarray(roll_rad, dtype=np.float64)
    p = np.asarray(pitch_rad, dtype=np.float64)
    r, p = np.broadcast_arrays(r, p)
    return np.stack([-np.sin(r) * np.cos(p), np.cos(r) * np.cos(p), np.sin(p)], -1)


def roll_pitch_from_gravity(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`gravity_from_roll_pitch`: g (..., 3) (any length) -> (roll (...), pitch (...)).

    pitch in [-pi/2, pi/2], roll in (-pi, pi]; roll is undefined (returned as 0) when the camera
    looks straight up or down.
    """
    g = _unit(g)
    pitch = np.arcsin(np.clip(g[..., 2], -1.0, 1.0))
    roll = np.arctan2(-g[..., 0], g[..., 1])
    return roll, pitch


def gravity_aligned_frame(g: np.ndarray) -> np.ndarray:
    """Rotation from the camera frame to the gravity-aligned frame.

    g (..., 3) down in the camera frame -> R_world_from_cam (..., 3, 3) with
    ``v_world = R_world_from_cam @ v_cam``: world y = g, world z = camera forward (0, 0, 1)
    projected onto the plane orthogonal to g, world x = y × z. When the camera looks (nearly)
    straight down or up the forward axis has no horizontal part, and the image's up direction
    (0, -1, 0) (resp. down) is used as the heading instead: the direction the camera would face
    if tilted back to level.
    """
    g = _unit(g)
    fwd = np.broadcast_to(np.array([0.0, 0.0, 1.0]), g.shape)
    z = fwd - np.sum(fwd * g, -1, keepdims=True) * g
    # sign(g_z) picks the image edge that faces forward once the camera is levelled.
    alt = np.stack([np.zeros_like(g[..., 0]), -np.sign(g[..., 2]), np.zeros_like(g[..., 0])], -1)
    alt = alt - np.sum(alt * g, -1, keepdims=True) * g
    z = np.where(np.linalg.norm(z, axis=-1, keepdims=True) > 1e-6, z, alt)
    z = _unit(z)
    x = np.cross(g, z)
    return np.stack([x, g, z], -2)


def upright_rotation(g: np.ndarray, yaw_rad: float | np.ndarray) -> np.ndarray:
    """R_cam of an upright box (local y = g) with yaw ``yaw_rad`` about g in the aligned frame.

    g (..., 3), yaw_rad (...) radians, broadcasting -> R_cam (..., 3, 3) = R_world_from_cam.T @
    rot_y(yaw). For g = (0, 1, 0) this is rot_y(yaw), so ``yaw_of`` returns yaw.
    """
    Rw = gravity_aligned_frame(g)
    return np.swapaxes(Rw, -1, -2) @ rot_y(yaw_rad)


def yaw_about_gravity(R_cam: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Yaw of a box about gravity, inverse of :func:`upright_rotation` for upright boxes.

    R_cam (..., 3, 3), g (..., 3) -> (...) radians in (-pi, pi]: ``yaw_of`` taken in the
    gravity-aligned frame.
    """
    return yaw_of(gravity_aligned_frame(g) @ np.asarray(R_cam, dtype=np.float64))


def fit_ground_plane_ransac(
    points: np.ndarray,
    approx_down: np.ndarray | tuple[float, float, float] = (0.0, 1.0, 0.0),
    max_angle_deg: float = 30.0,
    distance_threshold: float = 0.03,
    iterations: int = 256,
    rng: np.random.Generator | int | None = None,
    candidate_quantile: float = 0.5,
    max_score_points: int = 20000,
    max_below_share: float | None = None,
    below_margin_rel: float = 0.02,
) -> tuple[np.ndarray, float, int]:
    """RANSAC fit of the floor plane; its normal is a gravity estimate.

    points (N, 3) m in the camera frame (non-finite rows ignored). Only candidate floor points
    are used: those whose coordinate along ``approx_down`` is at least its ``candidate_quantile``
    quantile (the floor is the lowest surface in view). Hypotheses are planes through 3 random
    candidates whose normal is within ``max_angle_deg`` of approx_down and that lie below the
    camera; each is scored by the candidates within ``distance_threshold`` m (a random subset of
    at most ``max_score_points``). The best plane is refit to its inliers by least squares.

    max_below_share: when given, the floor is the lowest large surface: a hypothesis with more
    than this share of the scored points beyond it (farther from the camera than the plane by
    3 x distance_threshold + below_margin_rel x depth, i.e. under the floor) is refused. Without
    it, a large horizontal top (a bed, a table filling the view) can outscore the visible floor.

    rng: a Generator, a seed, or None (seed 0), so the result is deterministic.
    Returns (normal_down (3,), offset, inlier_count): the plane is normal_down . x = offset with
    normal_down the unit normal pointing from the camera towards the floor (so offset > 0 is the
    camera's height above it, in m), and inlier_count the number of input points within
    distance_threshold of it. With no acceptable plane: (unit approx_down, nan, 0).
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    down = _unit(np.asarray(approx_down, dtype=np.float64))
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    fail = (down, float("nan"), 0)
    if pts.shape[0] < 3:
        return fail
    h = pts @ down
    cand = pts[h >= np.quantile(h, candidate_quantile)]
    if cand.shape[0] < 3:
        return fail
    score_pts = cand
    if cand.shape[0] > max_score_points:
        score_pts = cand[rng.choice(cand.shape[0], max_score_points, replace=False)]

    cos_max = np.cos(np.deg2rad(max_angle_deg))
    # How far beyond a plane a point must lie to count as under it: noise grows with depth.
    below_margin = 3.0 * distance_threshold + below_margin_rel * np.abs(score_pts[:, 2])
    best_n, best_o, best_score = None, 0.0, -1
    for s in range(0, iterations, 64):
        k = min(64, iterations - s)
        idx = rng.integers(0, cand.shape[0], size=(k, 3))
        p0, p1, p2 = cand[idx[:, 0]], cand[idx[:, 1]], cand[idx[:, 2]]
        n = np.cross(p1 - p0, p2 - p0)
        norm = np.linalg.norm(n, axis=-1)
        ok = norm > 1e-12
        n = n / np.where(ok, norm, 1.0)[:, None]
        n *= np.where(n @ down < 0, -1.0, 1.0)[:, None]
        off = np.sum(n * p0, -1)
        ok &= (n @ down >= cos_max) & (off > 0)
        if not np.any(ok):
            continue
        n, off = n[ok], off[ok]
        signed = score_pts @ n.T - off  # (S, k) > 0 beyond the plane
        score = (np.abs(signed) < distance_threshold).sum(axis=0)
        if max_below_share is not None:
            below = (signed > below_margin[:, None]).mean(axis=0)
            score = np.where(below <= max_below_share, score, -1)
        j = int(np.argmax(score))
        if score[j] > best_score and score[j] >= 0:
            best_n, best_o, best_score = n[j], float(off[j]), int(score[j])
    if best_n is None:
        return fail

    inl = cand[np.abs(cand @ best_n - best_o) < distance_threshold]
    if inl.shape[0] >= 3:
        mu = inl.mean(axis=0)
        n_ref = np.linalg.svd(inl - mu, full_matrices=False)[2][-1]
        n_ref = n_ref if n_ref @ down >= 0 else -n_ref
        o_ref = float(n_ref @ mu)
        # Keep the refit only if it still satisfies the hypothesis constraints.
        if n_ref @ down >= cos_max and o_ref > 0:
            best_n, best_o = n_ref, o_ref
    count = int(np.sum(np.abs(pts @ best_n - best_o) < distance_threshold))
    return best_n, best_o, count
