"""The one 3D box type and its conversions.

Conventions (ARCHITECTURE.md): camera frame x right, y down, z forward, metres.
A box is ``center_cam`` (3,), ``dimensions`` (W, H, L) in metres and ``R_cam`` (3, 3) whose
columns are the box's local axes in the camera frame: local x spans L, local y spans H,
local z spans W (Omni3D). Corners follow the Omni3D / PyTorch3D unit-box order over local
(x, y, z): (0,0,0),(1,0,0),(1,1,0),(0,1,0),(0,0,1),(1,0,1),(1,1,1),(0,1,1).

Every function accepts a single box or a batch: leading dimensions ``...`` broadcast.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# Unit-box corner order of Omni3D / PyTorch3D, over local (x, y, z).
UNIT_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=np.float64,
)
# The 12 edges of the cuboid as pairs of corner indices.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)
# The 6 faces as corner index quads (outward order not guaranteed).
BOX_FACES = np.array(
    [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [3, 2, 6, 7], [0, 3, 7, 4], [1, 2, 6, 5]]
)


def rot_y(angle_rad: float | np.ndarray) -> np.ndarray:
    """Rotation about the y axis. angle (...,) radians -> (..., 3, 3)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def local_extents(dimensions: np.ndarray) -> np.ndarray:
    """(W, H, L) (..., 3) -> extents along local (x, y, z) = (L, H, W) (..., 3)."""
    d = np.asarray(dimensions, dtype=np.float64)
    return d[..., [2, 1, 0]]


def box_corners(center: np.ndarray, dimensions: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Corners of boxes in the camera frame.

    center (..., 3) m, dimensions (..., 3) = (W, H, L) m, R (..., 3, 3) -> (..., 8, 3) m,
    in the Omni3D unit-box order.
    """
    center = np.asarray(center, dtype=np.float64)
    ext = local_extents(dimensions)
    local = (UNIT_CORNERS - 0.5) * ext[..., None, :]  # (..., 8, 3)
    return np.einsum("...ij,...kj->...ki", np.asarray(R, dtype=np.float64), local) + center[..., None, :]


@functools.lru_cache(maxsize=8)
def _unit_rims(n: int) -> np.ndarray:
    """(2n, 3) points on the unit cylinder's rims (radius 1, y = -1 and +1), read-only."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    unit = np.concatenate([np.column_stack([np.cos(a), np.full(n, s), np.sin(a)]) for s in (-1.0, 1.0)])
    unit.flags.writeable = False
    return unit


def cylinder_rim_points(center: np.ndarray, dimensions: np.ndarray, R: np.ndarray, n: int = 16) -> np.ndarray:
    """Points on the top and bottom rims of the upright (elliptic) cylinder inscribed in boxes.

    The cylinder's axis is the box's local y (spanning H); its rims are the ellipses with
    semi-axes L / 2 and W / 2 in the top and bottom faces. A round object's silhouette is its
    cylinder's, which is narrower than its box's: 2D boxes of round objects are compared with the
    bounds of these points. center (..., 3) m, dimensions (..., 3) = (W, H, L) m, R (..., 3, 3)
    -> (..., 2n, 3) m in the camera frame.
    """
    center = np.asarray(center, dtype=np.float64)
    ext = local_extents(dimensions)  # (..., 3) = (L, H, W) along local x, y, z
    local = 0.5 * _unit_rims(n) * ext[..., None, :]  # (..., 2n, 3)
    return np.einsum("...ij,...kj->...ki", np.asarray(R, dtype=np.float64), local) + center[..., None, :]


def yaw_of(R: np.ndarray) -> np.ndarray:
    """Yaw as WildDet3D's evaluator measures it: atan2(-R[2,0], R[0,0]). (..., 3, 3) -> (...,)."""
    R = np.asarray(R, dtype=np.float64)
    return np.arctan2(-R[..., 2, 0], R[..., 0, 0])


# Exact R_y(90°) and R_y(180°) (the latter as a column sign mask): no rounding from sin/cos.
_ROT_Y_90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
_FLIP_Y_180 = np.array([-1.0, 1.0, -1.0])


def canonicalize(dimensions: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unambiguous form of a box: W <= L and yaw in [0, pi).

    If W > L, W and L are swapped and R right-multiplied by R_y(90°) (a turn about the box's own
    height axis, which describes the same cuboid); then, if yaw = atan2(-R[2,0], R[0,0]) is
    outside [0, pi), R is right-multiplied by R_y(180°) (same cuboid again).
    dimensions (..., 3) = (W, H, L), R (..., 3, 3) -> (dimensions, R) of the same shapes.
    """
    dims = np.array(dimensions, dtype=np.float64, copy=True)
    R = np.array(R, dtype=np.float64, copy=True)
    swap = dims[..., 0] > dims[..., 2]
    if np.any(swap):
        dims[swap] = dims[swap][..., [2, 1, 0]]
        R[swap] = R[swap] @ _ROT_Y_90
    # Decide on the signs of (sin yaw, cos yaw) = (-R[2,0], R[0,0]) rather than on atan2: the
    # flip negates both exactly, so the test is stable and canonicalize idempotent. A yaw within
    # ~1e-12 rad of 0 or pi (rounding, e.g. rot_y(pi)) is taken as 0, so it may come out as -1e-16.
    s, c = -R[..., 2, 0], R[..., 0, 0]
    tol = 1e-12 * np.hypot(s, c)
    flip = (s < -tol) | ((np.abs(s) <= tol) & (c < 0))
    if np.any(flip):
        R[flip] = R[flip] * _FLIP_Y_180
    return dims, R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), scalar first (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    q = Rotation.from_matrix(flat).as_quat()  # scalar last
    q = q[:, [3, 0, 1, 2]]
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(*R.shape[:-2], 4)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) scalar first -> rotation matrices (..., 3, 3). Normalises q."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, 4)
    R = Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix()
    return R.reshape(*q.shape[:-1], 3, 3)


def to_10d(center: np.ndarray, dimensions: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Box -> 10-D vector (cx, cy, cz, W, H, L, qw, qx, qy, qz). Shapes broadcast: (..., 10)."""
    center = np.asarray(center, dtype=np.float64)
    return np.concatenate([center, np.asarray(dimensions, dtype=np.float64), matrix_to_quat(R)], -1)


def from_10d(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10-D vector (..., 10) -> (center (..., 3), dimensions (..., 3), R (..., 3, 3))."""
    v = np.asarray(v, dtype=np.float64)
    return v[..., :3], v[..., 3:6], quat_to_matrix(v[..., 6:10])


def corners_to_box(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`box_corners` for corners in the Omni3D order.

    corners (..., 8, 3) -> (center, dimensions (W, H, L), R). R is re-orthonormalised (SVD), so
    slightly noisy corners still give a proper rotation.
    """
    c = np.asarray(corners, dtype=np.float64)
    center = c.mean(axis=-2)
    ax = c[..., 1, :] - c[..., 0, :]  # local x, spans L
    ay = c[..., 3, :] - c[..., 0, :]  # local y, spans H
    az = c[..., 4, :] - c[..., 0, :]  # local z, spans W
    L, H, W = (np.linalg.norm(a, axis=-1) for a in (ax, ay, az))
    M = np.stack([ax / L[..., None], ay / H[..., None], az / W[..., None]], -1)
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    det = np.linalg.det(R)
    if np.any(det < 0):
        U[det < 0, :, -1] *= -1
        R = U @ Vt
    return center, np.stack([W, H, L], -1), R


@dataclass(frozen=True)
class Box3D:
    """One box in the camera frame. center_cam (3,) m; dimensions (W, H, L) m; R_cam (3, 3)."""

    center_cam: np.ndarray
    dimensions: np.ndarray
    R_cam: np.ndarray

    @classmethod
    def from_lists(cls, center, dimensions, R) -> Box3D:
        return cls(
            np.asarray(center, dtype=np.float64),
            np.asarray(dimensions, dtype=np.float64),
            np.asarray(R, dtype=np.float64).reshape(3, 3),
        )

    def corners(self) -> np.ndarray:
        """(8, 3) corners in the Omni3D order."""
        return box_corners(self.center_cam, self.dimensions, self.R_cam)

    def canonical(self) -> Box3D:
        d, R = canonicalize(self.dimensions, self.R_cam)
        return Box3D(self.center_cam.copy(), d, R)

    def to_10d(self) -> np.ndarray:
        return to_10d(self.center_cam, self.dimensions, self.R_cam)

    def as_row(self) -> dict:
        """Plain lists for a table row: center_cam, dimensions, R_cam (3x3 nested)."""
        return {
            "center_cam": [float(x) for x in self.center_cam],
            "dimensions": [float(x) for x in self.dimensions],
            "R_cam": [[float(x) for x in r] for r in self.R_cam],
        }
