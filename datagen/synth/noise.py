"""Sensor models that turn a clean depth map into what a depth camera or a LiDAR would report.

Inputs and outputs are (H, W) float32 depth z in metres with 0 = no measurement. The parameters
and their meaning are documented on :class:`datagen.synth.presets.DepthNoise` and
:class:`datagen.synth.presets.LidarNoise` (row pattern) and :class:`datagen.synth.presets.SpinningLidar`
(a spinning multi-beam sensor, simulated by casting its beams). Every random draw has a fixed size, so the amount of
randomness consumed does not depend on the image content.
"""

from __future__ import annotations

import numpy as np

from datagen.synth.presets import DepthNoise, LidarNoise, SpinningLidar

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


def projector_shadow(depth_m: np.ndarray, fx: float, baseline_m: float, max_shift_px: int = 96) -> np.ndarray:
    """(H, W) bool: pixels the projector of a structured-light sensor cannot light.

    depth_m (H, W) clean depth z m (0 = nothing); fx px; the projector sits ``baseline_m`` left of
    the camera (camera frame -x). A pixel at depth z is shadowed when the pixel k columns to its
    left is nearer than z f b / (f b + k z): the projector's ray to it passes behind that surface
    (the ray's point seen k columns left has that depth). k runs to ``max_shift_px``.
    """
    z = np.asarray(depth_m, dtype=np.float64)
    H, W = z.shape
    fb = float(fx) * float(baseline_m)
    shadow = np.zeros((H, W), dtype=bool)
    if fb <= 0:
        return shadow
    valid = z > 0
    zz = np.where(valid, z, np.inf)
    for k in range(1, min(max_shift_px, W - 1) + 1):
        ray = z[:, k:] * fb / (fb + k * z[:, k:])
        shadow[:, k:] |= valid[:, k:] & (zz[:, :-k] < ray - 1e-6)
    return shadow


def dense_depth_noise(depth_m: np.ndarray, cos_incidence: np.ndarray, rng: Rng, p: DepthNoise,
                      albedo: np.ndarray | None = None, specular: np.ndarray | None = None,
                      fx: float | None = None) -> np.ndarray:
    """Kinect-like measurement of a clean depth map.

    depth_m (H, W) m (0 = nothing there); cos_incidence (H, W) |cos| of the angle between surface
    normal and viewing ray; albedo (H, W) mean albedo in [0, 1], specular (H, W) bool and fx (px)
    for the structured-light effects of ``p`` (ignored when those are off). Returns (H, W) float32
    m, 0 = no measurement. The draws of the effects that are off are not made, so a preset without
    them gives the same bytes as before they existed.
    """
    z = depth_m.astype(np.float64)
    valid = z > 0
    H, W = z.shape
    # Flying pixels: at a depth edge the sensor averages the two surfaces.
    nb, step = _largest_neighbour_step(z, valid)
    edge = valid & (step > p.edge_threshold_m)
    edge_hole = np.zeros((H, W), dtype=bool)
    if p.edge_hole_prob > 0:
        edge_hole = edge & (rng.random((H, W)) < p.edge_hole_prob)
    fly = edge & ~edge_hole & (rng.random((H, W)) < p.flying_prob)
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
    drop |= edge_hole
    extra = np.zeros((H, W))
    if p.dark_dropout > 0 and p.dark_albedo > 0 and albedo is not None:
        extra += p.dark_dropout * np.clip(1.0 - np.asarray(albedo, dtype=np.float64) / p.dark_albedo, 0.0, 1.0)
    if p.specular_dropout > 0 and specular is not None:
        extra = np.where(np.asarray(specular, dtype=bool), np.maximum(extra, p.specular_dropout), extra)
    if p.far_dropout > 0 and p.far_dropout_start_m is not None:
        span = max(p.max_range_m - p.far_dropout_start_m, 1e-6)
        extra += p.far_dropout * np.clip((z - p.far_dropout_start_m) / span, 0.0, 1.0)
    if p.dark_dropout > 0 or p.specular_dropout > 0 or p.far_dropout > 0:
        drop |= rng.random((H, W)) < extra
    if p.shadow_baseline_m > 0 and fx is not None:
        drop |= projector_shadow(depth_m, fx, p.shadow_baseline_m)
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


def spinning_lidar_rays(K: np.ndarray, width: int, height: int, rng: Rng, p: SpinningLidar) -> np.ndarray:
    """Unit beam directions (n, 3) in the camera frame of one sweep of a spinning LiDAR over the
    camera's horizontal field of view (plus 2° each side): every elevation of ``p`` at every
    azimuth step, the azimuths offset by a random phase. Ordered beam-major (all azimuths of the
    top beam first). The lidar's axes are the camera's (rigid mount): elevation is measured from
    the camera's x-z plane, up positive; azimuth about the camera's up axis, 0 = forward (+z)."""
    fx = float(K[0, 0])
    half = max(np.arctan2(float(K[0, 2]) + 0.5, fx), np.arctan2(width - 0.5 - float(K[0, 2]), fx))
    half += np.deg2rad(2.0)
    step = np.deg2rad(p.azimuth_step_deg)
    phase = float(rng.uniform(0.0, step))
    az = np.arange(-half + phase, half, step)
    el = np.deg2rad(np.asarray(p.elevations_deg(), dtype=np.float64))
    e, a = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(e) * np.sin(a), -np.sin(e), np.cos(e) * np.cos(a)], -1).reshape(-1, 3)


def spinning_lidar_depth(
    hits: dict[str, np.ndarray], dirs_cam: np.ndarray, K: np.ndarray, width: int, height: int, rng: Rng,
    p: SpinningLidar,
) -> np.ndarray:
    """The (height, width) float32 depth map (z m, 0 = no return) of one LiDAR sweep projected into
    the camera, KITTI-style.

    hits: what :func:`datagen.synth.render.render` returns as ``lidar`` for rays from the LiDAR's
    origin (``p.origin_cam_m`` in the camera frame) along ``dirs_cam`` (n, 3) unit, camera frame.
    Detection, dropouts and range noise follow :class:`SpinningLidar`; each return lands on the
    pixel nearest its projection, and the nearest depth wins where several share one pixel.
    """
    n = dirs_cam.shape[0]
    r = hits["range_m"]
    # Fixed-size draws, whatever the scene holds.
    jitter = np.exp(p.reflect_jitter * rng.standard_normal(n))
    u_glass, u_drop = rng.random(n), rng.random(n)
    noise = rng.standard_normal(n) * p.sigma_m
    hit = np.isfinite(r) & (r <= p.max_range_m)
    rr = np.where(hit, r, 1.0)
    strength = hits["albedo"] * np.abs(hits["cos_incidence"]) ** p.cos_power
    needed = p.reflect_min * (rr / p.ref_range_m) ** 2 * jitter
    ok = hit & (strength >= needed) & (u_drop >= p.dropout) & (~hits["glass"] | (u_glass < p.glass_return))
    X = np.asarray(p.origin_cam_m, dtype=np.float64) + dirs_cam * (rr + noise)[:, None]
    ok &= X[:, 2] > 0.1
    X = X[ok]
    uvw = X @ np.asarray(K, dtype=np.float64).T
    col = np.round(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    row = np.round(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    z, col, row = X[inside, 2], col[inside], row[inside]
    out = np.full(height * width, np.inf)
    np.minimum.at(out, row * width + col, z)
    out[~np.isfinite(out)] = 0.0
    return out.reshape(height, width).astype(np.float32)
