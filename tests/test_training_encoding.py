"""Tests for training.encoding: WildDet3D's 12-D box target, its round trip and torch/numpy agreement."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from datagen.geometry import (
    backproject_depth,
    box_corners,
    canonicalize,
    iou_3d,
    project_boxes,
    project_points,
    rot_y,
    yaw_of,
)
from training.encoding import (
    CENTER_SCALE,
    DEPTH_LOG_SCALE,
    DIM_LOG_SCALE,
    canonicalize_torch,
    decode_boxes,
    encode_boxes,
    matrix_to_rotation_6d,
    project_points_torch,
    rotation_6d_to_matrix,
    unproject_points_torch,
)

ROT_Y_90 = rot_y(np.pi / 2)
ROT_Y_180 = rot_y(np.pi)


def _random_K(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    shape = () if n is None else (n,)
    K = np.zeros((*shape, 3, 3))
    K[..., 0, 0] = rng.uniform(200, 2000, shape)
    K[..., 1, 1] = K[..., 0, 0] * rng.uniform(0.9, 1.1, shape)
    K[..., 0, 1] = rng.uniform(-2, 2, shape)  # small skew: decoding must not assume none
    K[..., 0, 2] = rng.uniform(200, 1000, shape)
    K[..., 1, 2] = rng.uniform(150, 700, shape)
    K[..., 2, 2] = 1.0
    return K


def _random_scene(n: int, seed: int, full_rotation: bool = False, batched_K: bool = False):
    """Boxes with random yaw in (-pi, pi], tilt up to 30°, dims often W > L, z in [1, 60] m, and
    2D boxes near (not centred on) the projection, as a detector's would be."""
    rng = np.random.default_rng(seed)
    K = _random_K(rng, n if batched_K else None)
    if full_rotation:
        R = Rotation.random(n, random_state=seed).as_matrix()
    else:
        yaw = rng.uniform(-np.pi, np.pi, n)
        tilt = Rotation.from_euler("xz", rng.uniform(-np.pi / 6, np.pi / 6, (n, 2))).as_matrix()
        R = tilt @ rot_y(yaw)
    dims = rng.uniform(0.1, 5.0, (n, 3))
    z = rng.uniform(1.0, 60.0, n)
    center = np.stack([rng.uniform(-0.5, 0.5, n) * z, rng.uniform(-0.3, 0.3, n) * z, z], -1)
    b = project_boxes(center, dims, R, K).unclipped_xyxy
    boxes2d = b + rng.normal(scale=5.0, size=b.shape)
    boxes2d = np.concatenate(
        [np.minimum(boxes2d[:, :2], boxes2d[:, 2:]), np.maximum(boxes2d[:, :2], boxes2d[:, 2:])], 1
    )
    return center, dims, R, boxes2d, K


def _same_point_sets(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    d = np.linalg.norm(a[..., :, None, :] - b[..., None, :, :], axis=-1)
    return bool(np.all(d.min(axis=-1) < atol) and np.all(d.min(axis=-2) < atol))


@pytest.mark.parametrize("full_rotation", [False, True])
@pytest.mark.parametrize("batched_K", [False, True])
def test_round_trip_numpy(full_rotation: bool, batched_K: bool) -> None:
    center, dims, R, boxes2d, K = _random_scene(300, seed=1, full_rotation=full_rotation, batched_K=batched_K)
    assert np.any(dims[:, 0] > dims[:, 2]) and np.any(dims[:, 0] < dims[:, 2])
    t = encode_boxes(center, dims, R, boxes2d, K)
    assert t.shape == (300, 12) and isinstance(t, np.ndarray) and np.all(np.isfinite(t))
    c2, d2, R2 = decode_boxes(t, boxes2d, K)
    np.testing.assert_allclose(c2, center, rtol=1e-9, atol=1e-9)
    # Same cuboid: corners agree as sets, IoU 1 ...
    assert _same_point_sets(box_corners(c2, d2, R2), box_corners(center, dims, R), atol=1e-8)
    np.testing.assert_allclose(iou_3d(c2, d2, R2, center, dims, R), 1.0, atol=1e-6)
    # ... and it is exactly the canonical form of the input.
    dc, Rc = canonicalize(dims, R)
    np.testing.assert_allclose(d2, dc, rtol=1e-12)
    np.testing.assert_allclose(R2, Rc, atol=1e-12)


def test_round_trip_torch_float32_and_agreement_with_numpy() -> None:
    center, dims, R, boxes2d, K = _random_scene(200, seed=2)
    t_np = encode_boxes(center, dims, R, boxes2d, K)
    as64 = [torch.from_numpy(x) for x in (center, dims, R, boxes2d, K)]
    t64 = encode_boxes(*as64)
    assert isinstance(t64, torch.Tensor) and t64.dtype == torch.float64
    np.testing.assert_allclose(t64.numpy(), t_np, atol=1e-12)
    c64, d64, R64 = decode_boxes(t64, as64[3], as64[4])
    c_np, d_np, R_np = decode_boxes(t_np, boxes2d, K)
    np.testing.assert_allclose(c64.numpy(), c_np, atol=1e-12)
    np.testing.assert_allclose(R64.numpy(), R_np, atol=1e-12)

    as32 = [x.float() for x in as64]
    t32 = encode_boxes(*as32)
    assert t32.dtype == torch.float32
    c32, d32, R32 = decode_boxes(t32, as32[3], as32[4])
    np.testing.assert_allclose(c32.double().numpy(), center, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(
        iou_3d(c32.double().numpy(), d32.double().numpy(), R32.double().numpy(), center, dims, R), 1.0, atol=1e-3
    )


def test_known_values_follow_the_paper() -> None:
    """Δc = (proj - box centre) px / 10, d̂ = 2 ln z, (ŵ, ĥ, l̂) = 2 ln(W, H, L), r = first two rows."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    center = np.array([[1.0, 0.5, 10.0]])  # projects to (370, 265)
    box2d = np.array([[340.0, 250.0, 380.0, 270.0]])  # centre (360, 260)
    dims = np.array([[1.0, 2.0, 3.0]])  # W < L already; yaw 0
    t = encode_boxes(center, dims, np.eye(3)[None], box2d, K)[0]
    np.testing.assert_allclose(t[:2], [10.0 / CENTER_SCALE, 5.0 / CENTER_SCALE])
    np.testing.assert_allclose(t[2], DEPTH_LOG_SCALE * np.log(10.0))
    np.testing.assert_allclose(t[3:6], DIM_LOG_SCALE * np.log([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(t[6:], [1, 0, 0, 0, 1, 0])
    assert (CENTER_SCALE, DEPTH_LOG_SCALE, DIM_LOG_SCALE) == (10.0, 2.0, 2.0)
    # A box whose rows are not the identity: t[6:12] is R[0, :], R[1, :].
    R = Rotation.from_euler("xyz", [0.3, 0.7, -0.2]).as_matrix()
    _, Rc = canonicalize(dims[0], R)
    t = encode_boxes(center, dims, R[None], box2d, K)[0]
    np.testing.assert_allclose(t[6:], Rc[:2, :].reshape(6))


def test_symmetric_descriptions_encode_identically() -> None:
    """The 4 descriptions of one cuboid (W/L swap with R·R_y(90°), R·R_y(180°)) share one target."""
    center, dims, R, boxes2d, K = _random_scene(100, seed=3)
    t = encode_boxes(center, dims, R, boxes2d, K)
    swapped = dims[:, [2, 1, 0]]
    variants = [
        (swapped, R @ ROT_Y_90),
        (dims, R @ ROT_Y_180),
        (swapped, R @ ROT_Y_90 @ ROT_Y_180),
    ]
    for d, r in variants:
        assert _same_point_sets(box_corners(center, d, r), box_corners(center, dims, R), atol=1e-9)
        np.testing.assert_allclose(encode_boxes(center, d, r, boxes2d, K), t, atol=1e-9)


def test_decoded_boxes_are_canonical() -> None:
    center, dims, R, boxes2d, K = _random_scene(300, seed=4)
    _, d2, R2 = decode_boxes(encode_boxes(center, dims, R, boxes2d, K), boxes2d, K)
    assert np.all(d2[:, 0] <= d2[:, 2])
    yaw = yaw_of(R2)
    assert np.all((yaw >= -1e-12) & (yaw < np.pi))


def test_gram_schmidt_recovers_rotation() -> None:
    R = torch.from_numpy(Rotation.random(500, random_state=5).as_matrix())
    d6 = matrix_to_rotation_6d(R)
    assert d6.shape == (500, 6)
    torch.testing.assert_close(d6, R[:, :2, :].reshape(500, 6))
    torch.testing.assert_close(rotation_6d_to_matrix(d6), R, atol=1e-12, rtol=0)
    # A raw network output: rows scaled and not orthogonal. Gram–Schmidt still gives SO(3), keeps
    # the direction of the first row and the plane of the first two.
    g = torch.Generator().manual_seed(0)
    noisy = d6 * torch.rand(500, 1, generator=g) * 3 + 0.2 * torch.randn(500, 6, generator=g, dtype=torch.float64)
    M = rotation_6d_to_matrix(noisy)
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    torch.testing.assert_close(M @ M.transpose(-1, -2), eye, atol=1e-10, rtol=0)
    torch.testing.assert_close(torch.linalg.det(M), torch.ones(500, dtype=torch.float64))
    a1 = noisy[:, :3] / noisy[:, :3].norm(dim=-1, keepdim=True)
    torch.testing.assert_close(M[:, 0], a1)
    normal = torch.cross(noisy[:, :3], noisy[:, 3:], dim=-1)
    torch.testing.assert_close((M[:, 2] * normal).sum(-1), normal.norm(dim=-1))


def test_canonicalize_torch_agrees_with_numpy() -> None:
    rng = np.random.default_rng(6)
    n = 400
    R = Rotation.random(n, random_state=6).as_matrix()
    # Boundary cases: yaw exactly 0 / pi (rounded rot_y), W == L, upright boxes.
    R[:4] = rot_y(np.array([0.0, np.pi, -np.pi, np.pi / 2]))
    R[4:50] = rot_y(rng.uniform(-np.pi, np.pi, 46))
    dims = rng.uniform(0.1, 4.0, (n, 3))
    dims[:8, 2] = dims[:8, 0]
    d_np, R_np = canonicalize(dims, R)
    d_t, R_t = canonicalize_torch(torch.from_numpy(dims), torch.from_numpy(R))
    np.testing.assert_allclose(d_t.numpy(), d_np, atol=0)
    np.testing.assert_allclose(R_t.numpy(), R_np, atol=1e-15)
    # float32 agrees except where yaw sits within float32 noise of 0 / pi; there it is still the same cuboid.
    d32, R32 = canonicalize_torch(torch.from_numpy(dims).float(), torch.from_numpy(R).float())
    np.testing.assert_allclose(d32.double().numpy(), d_np, rtol=1e-6)
    far = np.abs(np.sin(yaw_of(R_np))) > 1e-4
    np.testing.assert_allclose(R32.double().numpy()[far], R_np[far], atol=1e-6)


def test_projection_twins_agree_with_numpy() -> None:
    rng = np.random.default_rng(7)
    K = _random_K(rng)
    pts = rng.normal(size=(50, 3)) + [0, 0, 8]
    uv = project_points(pts, K)
    uv_t = project_points_torch(torch.from_numpy(pts), torch.from_numpy(K))
    np.testing.assert_allclose(uv_t.numpy(), uv, atol=1e-9)
    Kn = _random_K(rng, 50)
    np.testing.assert_allclose(
        project_points_torch(torch.from_numpy(pts), torch.from_numpy(Kn)).numpy(), project_points(pts, Kn), atol=1e-9
    )
    back = unproject_points_torch(uv_t, torch.from_numpy(pts[:, 2]), torch.from_numpy(K))
    np.testing.assert_allclose(back.numpy(), pts, atol=1e-9)
    # And the numpy back-projection of a depth map lands on the same rays.
    depth = rng.uniform(1, 5, (6, 8))
    pc, pix = backproject_depth(depth, K)
    ours = unproject_points_torch(
        torch.from_numpy(pix.astype(np.float64)), torch.from_numpy(pc[:, 2]), torch.from_numpy(K)
    )
    np.testing.assert_allclose(ours.numpy(), pc, atol=1e-9)


def test_decode_is_differentiable() -> None:
    center, dims, R, boxes2d, K = _random_scene(4, seed=8)
    t = torch.from_numpy(encode_boxes(center, dims, R, boxes2d, K)).requires_grad_(True)
    b, k = torch.from_numpy(boxes2d), torch.from_numpy(K)

    def corners(x: torch.Tensor) -> torch.Tensor:
        c, d, r = decode_boxes(x, b, k)
        return c.sum() + d.sum() + r.sum()

    assert torch.autograd.gradcheck(corners, (t,))


def test_decode_canonical_flag_normalises_predictions() -> None:
    """A prediction in a non-canonical description decodes to the canonical box when asked to."""
    center, dims, R, boxes2d, K = _random_scene(100, seed=9)
    dc, Rc = canonicalize(dims, R)
    # Build a non-canonical 12-D vector by hand (swapped dims, R turned by 90°+180°).
    d_bad, R_bad = dc[:, [2, 1, 0]], Rc @ ROT_Y_90 @ ROT_Y_180
    t = encode_boxes(center, dc, Rc, boxes2d, K)
    t_bad = t.copy()
    t_bad[:, 3:6] = DIM_LOG_SCALE * np.log(d_bad)
    t_bad[:, 6:] = R_bad[:, :2, :].reshape(-1, 6)
    _, d_raw, R_raw = decode_boxes(t_bad, boxes2d, K)
    np.testing.assert_allclose(R_raw, R_bad, atol=1e-12)
    for out in (
        decode_boxes(t_bad, boxes2d, K, canonical=True),
        decode_boxes(torch.from_numpy(t_bad), torch.from_numpy(boxes2d), torch.from_numpy(K), canonical=True),
    ):
        d2, R2 = (np.asarray(x) for x in out[1:])
        np.testing.assert_allclose(d2, dc, rtol=1e-12)
        np.testing.assert_allclose(R2, Rc, atol=1e-12)


def test_mixed_numpy_and_torch_inputs_give_torch() -> None:
    center, dims, R, boxes2d, K = _random_scene(5, seed=10)
    t = encode_boxes(torch.from_numpy(center), dims, R, boxes2d, K)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float64
    np.testing.assert_allclose(t.numpy(), encode_boxes(center, dims, R, boxes2d, K), atol=1e-12)
