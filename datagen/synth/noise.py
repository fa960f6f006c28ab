"""Sensor models that turn a clean depth map into what a depth camera or a LiDAR would report.

Inputs and outputs are (H, W) float32 depth z in metres with 0 = no measurement. The parameters
and their meaning are documented on :class:`datagen.synth.presets.DepthNoise` and
:class:`datagen.synth.presets.LidarNoise`. Every random draw has a fixed size, so the amount of
randomness consumed does not depend on the image content.
"""

from __future__ import annotations

import numpy as np

from datagen.synth.presets import DepthNoise, LidarNoise

Rng = np.random.Generator


def _largest_neighbour_step(z: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel, the 4-neighbour depth (m) whose difference from it is largest, and that
    difference's magnitude (m; 0 where no valid neighbour). (H, W) each."""
    zp = np.pad(z, 1, mode="edge")
    vp = np.pad(valid, 1, mode="constant")
    best_nb = z.copy()
    best_step = np.zeros_like(z)
    H, W = z.shape
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = zp[1 + dr: 1 + dr + H, 1 + dc: 1 + dc + W]
        nb_valid = vp[1 + dr: 1 + dr + H, 1 + dc: 1 + dc + W] & valid
        step = np.where(nb_valid, np.abs(nb - z), 0.0)
        better = step > best_step
        best_step = np.where(better, step, best_step)
        best_nb = np.where(better, nb, best_nb)
    return best_nb, best_step


def dense_depth_noise(depth_m: np.ndarray, cos_incidence: np.ndarray, rng: Rng, p: DepthNoise) -> np.ndarray:
    """Kinect-like measurement of a clean depth map.

    depth_m (H, W) m (0 = nothing there); cos_incidence (H, W) |cos| of the angle between surface
    normal and viewing ray. Returns (H, W) float32 m, 0 = no measurement.
    """
    z = depth_m.astype(np.float64)
    valid = z > 0
    H, W = z.shape
    # Flying pixels: at a depth edge the sensor averages the two surfaces.
    nb, step = _largest_neighbour_step(z, valid)
    edge = valid & (step > p.edge_threshold_m)
    fly = edge & (rng.random((H, W)) < p.flying_prob)
    alpha = rng.random((H, W))
    z = np.where(fly, alpha * z + (1.0 - alpha) * nb, z)
    sigma = p.sigma0_m + p.sigma_quad_m_per_m2 * (z - p.sigma_z0_m) ** 2
    z = z + rng.standard_normal((H, W)) * sigma
    angle = np.degrees(np.arccos(np.clip(cos_incidence.astype(np.float64), 0.0, 1.0)))
    graze = np.clip((angle - p.grazing_start_deg) / max(90.0 - p.grazing_start_deg, 1e-6), 0.0, 1.0)
    drop = rng.random((H, W)) < p.dropout + p.grazing_dropout * graze
    n_blobs = int(rng.integers(p.hole_blobs[0], p.hole_blobs[1] + 1))
    centres = rng.random((n_blobs, 2)) * [W, H]
    radii = rng.uniform(*p.hole_radius_frac, n_blobs) * W
    rows, cols = np.ogrid[:H, :W]
    for (cx, cy), r in zip(centres, radii, strict=True):
        drop |= (cols - cx) ** 2 + (rows - cy) ** 2 <= r * r
    ok = valid & ~drop & (z >= p.min_range_m) & (z <= p.max_range_m)
    return np.where(ok, z, 0.0).astype(np.float32)


def lidar_sparse_depth(depth_m: np.ndarray, rng: Rng, p: LidarNoise) -> np.ndarray:
    """LiDAR-like sparse returns on evenly spaced scan lines (rows), every ``col_step``-th column.

    depth_m (H, W) clean depth m (0 = nothing). Returns (H, W) float32 m, 0 off the scan pattern
    and where no return came back.
    """
    H, W = depth_m.shape
    n_lines = min(int(rng.integers(p.n_lines[0], p.n_lines[1] + 1)), H)
    rows = np.unique(np.round(np.linspace(0, H - 1, n_lines)).astype(np.int64))
    cols = np.arange(int(rng.integers(p.col_step)), W, p.col_step)
    z = depth_m[np.ix_(rows, cols)].astype(np.float64)
    noisy = z + rng.standard_normal(z.shape) * (p.sigma_m + p.sigma_rel * z)
    ok = (z > 0) & (rng.random(z.shape) >= p.dropout) & (noisy > 0) & (noisy <= p.max_range_m)
    out = np.zeros((H, W), dtype=np.float32)
    out[np.ix_(rows, cols)] = np.where(ok, noisy, 0.0)
    return out
