"""Gravity from the image alone: the vertical vanishing point of line segments.

Conventions (ARCHITECTURE.md): camera frame x right, y down, z forward; pixel (col i, row j) has its
centre at (i, j) and ``K`` (3, 3) maps camera points to those coordinates. Gravity is a unit vector
in the camera frame pointing down.

Method (ours). Line segments come from OpenCV's LSD (``cv2.createLineSegmentDetector``). Each
segment with end points p1, p2 (px) spans an *interpretation plane* through the camera centre with
unit normal n = K⁻¹p1 × K⁻¹p2; a segment is the image of a 3D line of direction d only if n · d = 0.
The vertical direction d is found by RANSAC: a hypothesis is the intersection n_i × n_j of two
segments' planes (their vanishing point v = K d, which may lie at infinity), kept only within
``max_tilt_deg`` of the camera's down axis (0, 1, 0); its support is the summed length of the
segments whose image direction points at v within ``inlier_deg``. The best hypothesis is refined by
weighted least squares over its inliers (d = the eigenvector of Σ L_k n_k n_kᵀ with the smallest
eigenvalue, L_k the segment length) and the inliers are re-collected, a few times. Gravity is
±d, the sign chosen so that g_y > 0: gravity points down the image, which holds for a camera within
90° of upright.

Confidence (in [0, 1]) = inlier share × min(1, inliers / ``full_inliers``): the share is the inliers'
length over the length of every segment that could be vertical (its plane contains a direction
within ``max_tilt_deg`` of the down axis), so a scene whose near-vertical edges all agree scores
high, and a handful of agreeing segments scores low.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VanishingResult", "detect_segments", "vertical_vanishing_gravity"]


@dataclass(frozen=True)
class VanishingResult:
    """``gravity_cam`` (3,) unit, down, camera frame; ``vp_px`` (3,) the vertical vanishing point in
    homogeneous pixels (z = 0: at infinity); ``inliers`` / ``candidates`` segment counts; ``share``
    the inliers' length share of the candidates'; ``confidence`` in [0, 1]."""

    gravity_cam: np.ndarray
    vp_px: np.ndarray
    confidence: float
    inliers: int
    candidates: int
    share: float
    spread: float = 1.0


def detect_segments(gray: np.ndarray, min_length_px: float = 0.0) -> np.ndarray:
    """Line segments of a (H, W) uint8 image: (N, 4) float64 rows (x1, y1, x2, y2) px, pixel-centre
    convention, at least ``min_length_px`` long. LSD's end points lie within ~0.2 px of that
    convention (its edge of a step between columns 99 and 100 is at x ≈ 99.4)."""
    import cv2

    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"detect_segments expects a (H, W) uint8 image, got {gray.shape} {gray.dtype}")
    lines = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD).detect(gray)[0]
    if lines is None:
        return np.zeros((0, 4))
    seg = lines.reshape(-1, 4).astype(np.float64)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    return seg[length >= min_length_px]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _image_angles(vp: np.ndarray, mid: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Angle (rad) between each segment's direction and the line from its midpoint to each vanishing
    point. vp (H, 3) homogeneous px, mid (N, 2) px, u (N, 2) unit directions -> (H, N)."""
    wx = vp[:, None, 0] - mid[None, :, 0] * vp[:, None, 2]
    wy = vp[:, None, 1] - mid[None, :, 1] * vp[:, None, 2]
    cross = np.abs(u[None, :, 0] * wy - u[None, :, 1] * wx)
    dot = np.abs(u[None, :, 0] * wx + u[None, :, 1] * wy)
    return np.arctan2(cross, dot)


def vertical_vanishing_gravity(
    segments: np.ndarray,
    K: np.ndarray,
    max_tilt_deg: float = 40.0,
    inlier_deg: float = 1.5,
    iterations: int = 512,
    min_inliers: int = 4,
    full_inliers: int = 12,
    full_spread: float = 0.1,
    refine_rounds: int = 3,
    rng: np.random.Generator | int | None = None,
) -> VanishingResult | None:
    """Gravity from the vertical vanishing point of ``segments`` (see the module docstring).

    segments (N, 4) px (x1, y1, x2, y2) in the pixel convention of ``K`` (3, 3). Returns None when
    fewer than ``min_inliers`` segments support the best vertical direction. ``rng``: a Generator,
    a seed or None (seed 0), so the result is deterministic.
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    if seg.shape[0] < max(2, min_inliers):
        return None
    K = np.asarray(K, dtype=np.float64)
    Kinv = np.linalg.inv(K)
    p1 = np.c_[seg[:, :2], np.ones(len(seg))]
    p2 = np.c_[seg[:, 2:], np.ones(len(seg))]
    normals = _unit(np.cross(p1 @ Kinv.T, p2 @ Kinv.T))
    length = np.hypot(*(seg[:, 2:] - seg[:, :2]).T)
    # A plane holds a direction within t of the down axis iff its normal is at least 90° - t from it.
    sin_tilt = np.sin(np.deg2rad(max_tilt_deg))
    cand = np.abs(normals[:, 1]) <= sin_tilt
    cand &= length > 0
    n_cand = int(cand.sum())
    if n_cand < max(2, min_inliers):
        return None
    normals, length, seg = normals[cand], length[cand], seg[cand]
    mid = 0.5 * (seg[:, :2] + seg[:, 2:])
    u = _unit(seg[:, 2:] - seg[:, :2])
    tol = np.deg2rad(inlier_deg)
    cos_tilt = np.cos(np.deg2rad(max_tilt_deg))

    # Hypotheses: pairs drawn with probability proportional to length (long segments are reliable).
    prob = length / length.sum()
    i = rng.choice(n_cand, size=iterations, p=prob)
    j = rng.choice(n_cand, size=iterations, p=prob)
    d = np.cross(normals[i], normals[j])
    ok = (i != j) & (np.linalg.norm(d, axis=1) > 1e-9)
    d = _unit(d[ok])
    d *= np.where(d[:, 1] < 0, -1.0, 1.0)[:, None]
    d = d[d[:, 1] >= cos_tilt]
    if d.shape[0] == 0:
        return None
    score = np.zeros(d.shape[0])
    for s in range(0, d.shape[0], 128):  # bounded (H, N) blocks
        ang = _image_angles(d[s:s + 128] @ K.T, mid, u)
        score[s:s + 128] = ((ang < tol) * length[None, :]).sum(axis=1)
    best = d[int(np.argmax(score))]

    inl = _image_angles((best @ K.T)[None], mid, u)[0] < tol
    for _ in range(refine_rounds):
        if inl.sum() < 2:
            break
        A = (normals[inl] * length[inl, None] ** 2).T @ normals[inl]
        ref = np.linalg.eigh(A)[1][:, 0]
        ref = ref if ref[1] >= 0 else -ref
        if ref[1] < cos_tilt:
            break
        new = _image_angles((ref @ K.T)[None], mid, u)[0] < tol
        if new.sum() < inl.sum() * 0.9:
            break
        best, inl = ref, new
    n_in = int(inl.sum())
    if n_in < min_inliers:
        return None
    share = float(length[inl].sum() / length.sum())
    # How well the inliers' planes pin the direction down: planes of nearly parallel segments close
    # together in the image all contain a whole fan of directions.
    ev = np.linalg.eigvalsh((normals[inl] * (length[inl, None] ** 2)).T @ normals[inl])
    spread = float(np.sqrt(max(ev[1], 0.0) / ev[2])) if ev[2] > 0 else 0.0
    confidence = share * min(1.0, n_in / float(full_inliers)) * min(1.0, spread / full_spread)
    return VanishingResult(gravity_cam=best / np.linalg.norm(best), vp_px=best @ K.T, confidence=float(confidence),
                           inliers=n_in, candidates=n_cand, share=share, spread=spread)
