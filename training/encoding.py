"""WildDet3D's 12-D 3D box regression target: encoding and decoding, numpy or torch.

The paper ("3D box parameterization", Sec. "Deeply-supervised 3D detection head"):

    p_3d = (Δc_x, Δc_y, d̂, ŵ, ĥ, l̂, r_1, ..., r_6)

    "Center offset (Δc_x, Δc_y): the displacement between the 2D projection of the 3D center and
    the 2D box center, normalized by a scale factor s_c = 10."
    "Log-depth d̂ = s_d · log(d): the logarithm of the metric depth, scaled by s_d = 2.0."
    "Log-dimensions (ŵ, ĥ, l̂) = s_dim · log(w, h, l): the logarithm of physical dimensions in
    meters, scaled by s_dim = 2.0."
    "6D rotation (r_1, ..., r_6): the first two rows of the 3×3 rotation matrix, following the
    continuous 6D representation, from which the full rotation matrix is recovered via
    Gram–Schmidt orthogonalization."
    "Unambiguous rotation normalization ... applied to the ground-truth rotation and dimensions
    before loss computation: (1) Dimension ordering: if w > l, swap (w, l) and rotate by R_y(90°)
    so that w ≤ l always holds. (2) Yaw folding: fold the yaw angle into [0, π) by applying
    R_y(180°) when yaw < 0 or yaw ≥ π."
    "At inference, the 3D center is recovered by adding the predicted offset to the 2D box center,
    then back-projecting through K^-1 at the predicted depth d = exp(d̂ / s_d)."

What is implemented here, exactly (units and frames per ARCHITECTURE.md):

- ``t[0:2] = (project(center, K) - box2d_center) / 10`` in *pixels / 10*: the paper says
  "normalized by a scale factor s_c = 10", not by the box size; this is also what the QD-3DT /
  vis4d coders that 3D-MOOD and WildDet3D build on do (``center_scale = 10``). box2d_center is
  ((x1 + x2) / 2, (y1 + y2) / 2) of the XYXY box, project() the pinhole projection.
- ``t[2] = 2 · ln(z)`` with z the camera-frame z of the 3D centre in metres (the depth the
  decoder back-projects at; not the ray length).
- ``t[3:6] = 2 · ln(W, H, L)`` in metres, in the (W, H, L) order of ``dimensions`` (after the
  normalisation, so W ≤ L).
- ``t[6:12] = (R[0,0], R[0,1], R[0,2], R[1,0], R[1,1], R[1,2])``: the first two *rows* of R_cam
  (columns = local axes, so the rows are the camera x and y axes in box coordinates), which is
  also PyTorch3D's ``matrix_to_rotation_6d``. Decoding is PyTorch3D's ``rotation_6d_to_matrix``:
  b1 = a1/|a1|, b2 = (a2 - (b1·a2) b1)/|...|, b3 = b1 × b2, stacked as rows (a proper rotation:
  for R in SO(3) the third row is the cross product of the first two).
- The normalisation is ``datagen.geometry.canonicalize`` (numpy) or its torch twin
  :func:`canonicalize_torch` (tested to agree); it only permutes W/L and turns R about the box's
  own height axis, so the encoded cuboid is the input cuboid.

Because the target is canonical and Gram–Schmidt returns R exactly when its rows are already
orthonormal, ``decode_boxes(encode_boxes(box))`` is ``canonicalize(box)`` up to float rounding.
"""

from __future__ import annotations

from typing import overload

import numpy as np
import torch

from datagen.geometry import canonicalize, project_points

__all__ = [
    "CENTER_SCALE",
    "DEPTH_LOG_SCALE",
    "DIM_LOG_SCALE",
    "TARGET_DIM",
    "canonicalize_torch",
    "decode_boxes",
    "encode_boxes",
    "matrix_to_rotation_6d",
    "project_points_torch",
    "rotation_6d_to_matrix",
    "unproject_points_torch",
]

CENTER_SCALE = 10.0  # s_c: pixel offsets are divided by it
DEPTH_LOG_SCALE = 2.0  # s_d
DIM_LOG_SCALE = 2.0  # s_dim
TARGET_DIM = 12

Array = np.ndarray | torch.Tensor


# ----------------------------------------------------------------------------- torch primitives


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """First two rows of rotation matrices: R (..., 3, 3) -> (..., 6), row-major (PyTorch3D's order)."""
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def rotation_6d_to_matrix(d6: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Gram–Schmidt of the 6-D representation into rows of a rotation: (..., 6) -> (..., 3, 3).

    Differentiable; ``eps`` guards the normalisations against a zero-length row (an untrained
    network can output one), at the cost of a non-unit row in that degenerate case only.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(eps)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True).clamp_min(eps)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-2)


def project_points_torch(points_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Torch twin of ``datagen.geometry.project_points``: (..., 3) m, K (3, 3) or (..., 3, 3) -> (..., 2) px.

    Points with z <= 0 give meaningless values (as in the numpy version); mask them by z > 0.
    """
    uvw = (K @ points_cam.unsqueeze(-1)).squeeze(-1) if K.dim() > 2 else points_cam @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3]


def unproject_points_torch(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points at z = depth on the rays of pixels uv.

    uv (..., 2) px, depth (...,) metres of z (not ray length), K (3, 3) or (..., 3, 3) -> (..., 3) m.
    Solving K x = (u, v, 1) handles skew and a K whose last row is not exactly (0, 0, 1).
    """
    hom = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    Kb = K.expand(*uv.shape[:-1], 3, 3) if K.dim() == 2 else K
    rays = torch.linalg.solve(Kb, hom.unsqueeze(-1)).squeeze(-1)
    return rays * (depth / rays[..., 2]).unsqueeze(-1)


_ROT_Y_90 = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0))
_FLIP_Y_180 = (-1.0, 1.0, -1.0)


def canonicalize_torch(dims: torch.Tensor, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Torch twin of ``datagen.geometry.canonicalize`` (W <= L, yaw in [0, pi)), batched, on any device.

    dims (..., 3) = (W, H, L) m, R (..., 3, 3) columns = local axes in the camera frame -> same shapes.
    Same decisions as the numpy version: swap W/L with R @ R_y(90°) when W > L, then R @ R_y(180°)
    when (sin yaw, cos yaw) = (-R[2,0], R[0,0]) says yaw is outside [0, pi). Gradients flow through
    the selected branch (the choice itself is piecewise constant).
    """
    rot90 = torch.tensor(_ROT_Y_90, dtype=R.dtype, device=R.device)
    flip = torch.tensor(_FLIP_Y_180, dtype=R.dtype, device=R.device)
    swap = dims[..., 0] > dims[..., 2]
    dims = torch.where(swap[..., None], dims[..., [2, 1, 0]], dims)
    R = torch.where(swap[..., None, None], R @ rot90, R)
    s, c = -R[..., 2, 0], R[..., 0, 0]
    # The numpy version's 1e-12 relative tolerance is below float32 resolution; scale it by dtype.
    rel = 1e-12 if R.dtype == torch.float64 else 1e-6
    tol = rel * torch.hypot(s, c)
    do_flip = (s < -tol) | ((s.abs() <= tol) & (c < 0))
    R = torch.where(do_flip[..., None, None], R * flip, R)
    return dims, R


# ----------------------------------------------------------------------------- encode / decode


def _box_centers(boxes2d: Array) -> Array:
    return (boxes2d[..., :2] + boxes2d[..., 2:]) / 2.0


@overload
def encode_boxes(
    center: np.ndarray, dims: np.ndarray, R: np.ndarray, boxes2d: np.ndarray, K: np.ndarray
) -> np.ndarray: ...
@overload
def encode_boxes(
    center: torch.Tensor, dims: torch.Tensor, R: torch.Tensor, boxes2d: torch.Tensor, K: torch.Tensor
) -> torch.Tensor: ...
def encode_boxes(center: Array, dims: Array, R: Array, boxes2d: Array, K: Array) -> Array:
    """Ground-truth 3D boxes -> WildDet3D's 12-D regression targets (see the module docstring).

    center (N, 3) m camera frame, z > 0; dims (N, 3) = (W, H, L) m, > 0; R (N, 3, 3) columns =
    local axes in the camera frame; boxes2d (N, 4) XYXY px, the 2D box each target is relative to;
    K (3, 3) or (N, 3, 3) px. Returns (N, 12) =
    ((u_c - x_c) / 10, (v_c - y_c) / 10, 2 ln z, 2 ln W, 2 ln H, 2 ln L, R[0, :], R[1, :]) of the
    canonical box (W <= L, yaw in [0, pi)), where (u_c, v_c) = project(center, K) and (x_c, y_c)
    is the 2D box centre. Leading dims other than N also work.

    If any argument is a torch tensor the computation is torch (on the tensors' device, dtype of
    ``center``) and a tensor is returned; otherwise it is numpy float64 and an ndarray is returned.
    """
    if any(isinstance(x, torch.Tensor) for x in (center, dims, R, boxes2d, K)):
        ref = next(x for x in (center, dims, R, boxes2d, K) if isinstance(x, torch.Tensor))
        dtype = center.dtype if isinstance(center, torch.Tensor) and center.is_floating_point() else torch.float32
        c, d, r, b, k = (torch.as_tensor(x, dtype=dtype, device=ref.device) for x in (center, dims, R, boxes2d, K))
        d, r = canonicalize_torch(d, r)
        offset = (project_points_torch(c, k) - _box_centers(b)) / CENTER_SCALE
        depth = DEPTH_LOG_SCALE * torch.log(c[..., 2:3])
        log_dims = DIM_LOG_SCALE * torch.log(d)
        return torch.cat([offset, depth, log_dims, matrix_to_rotation_6d(r)], dim=-1)

    c, d, r, b, k = (np.asarray(x, dtype=np.float64) for x in (center, dims, R, boxes2d, K))
    d, r = canonicalize(d, r)
    offset = (project_points(c, k) - _box_centers(b)) / CENTER_SCALE
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = DEPTH_LOG_SCALE * np.log(c[..., 2:3])
        log_dims = DIM_LOG_SCALE * np.log(d)
    return np.concatenate([offset, depth, log_dims, r[..., :2, :].reshape(*r.shape[:-2], 6)], axis=-1)


@overload
def decode_boxes(
    targets: np.ndarray, boxes2d: np.ndarray, K: np.ndarray, canonical: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
@overload
def decode_boxes(
    targets: torch.Tensor, boxes2d: torch.Tensor, K: torch.Tensor, canonical: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]: ...
def decode_boxes(targets: Array, boxes2d: Array, K: Array, canonical: bool = False) -> tuple[Array, Array, Array]:
    """12-D encodings (predicted or target) -> 3D boxes in the camera frame.

    targets (N, 12) as produced by :func:`encode_boxes`; boxes2d (N, 4) XYXY px, the 2D boxes the
    offsets are relative to (at inference, the predicted 2D boxes); K (3, 3) or (N, 3, 3) px.
    Returns center (N, 3) m, dims (N, 3) = (W, H, L) m, R (N, 3, 3) (columns = local axes):
    (u, v) = box centre + 10 · offset, z = exp(t_2 / 2), center = z-scaled K^-1 (u, v, 1),
    dims = exp(t_3:6 / 2), R = Gram–Schmidt of the two rows t_6:12.

    ``canonical=True`` also applies the unambiguous normalisation, which the paper applies "to
    predictions at inference time before evaluation"; encodings of ground truth decode to the
    canonical box either way. The torch path is differentiable (apart from that flag's discrete
    choice) and runs on the tensors' device; numpy in gives numpy float64 out.
    """
    if any(isinstance(x, torch.Tensor) for x in (targets, boxes2d, K)):
        ref = next(x for x in (targets, boxes2d, K) if isinstance(x, torch.Tensor))
        dtype = targets.dtype if isinstance(targets, torch.Tensor) and targets.is_floating_point() else torch.float32
        t, b, k = (torch.as_tensor(x, dtype=dtype, device=ref.device) for x in (targets, boxes2d, K))
        uv = _box_centers(b) + CENTER_SCALE * t[..., 0:2]
        z = torch.exp(t[..., 2] / DEPTH_LOG_SCALE)
        center = unproject_points_torch(uv, z, k)
        dims = torch.exp(t[..., 3:6] / DIM_LOG_SCALE)
        R = rotation_6d_to_matrix(t[..., 6:12])
        if canonical:
            dims, R = canonicalize_torch(dims, R)
        return center, dims, R

    t, b, k = (np.asarray(x, dtype=np.float64) for x in (targets, boxes2d, K))
    center_t, dims_t, R_t = decode_boxes(torch.from_numpy(t), torch.from_numpy(b), torch.from_numpy(k))
    center, dims, R = center_t.numpy(), dims_t.numpy(), R_t.numpy()
    if canonical:
        # The numpy path uses the numpy canonicalize, so numpy callers get the reference one.
        dims, R = canonicalize(dims, R)
    return center, dims, R
