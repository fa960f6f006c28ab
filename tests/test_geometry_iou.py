"""Tests for datagen.geometry.iou: 2D IoU/GIoU and exact oriented 3D IoU."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from datagen.geometry import (
    box_volume,
    canonicalize,
    giou_2d,
    intersection_volume_3d,
    iou_2d,
    iou_2d_matrix,
    iou_3d,
    iou_3d_matrix,
    local_extents,
    rot_y,
)

I3 = np.eye(3)
ONE = np.ones(3)
O3 = np.zeros(3)


def _random_pairs(n: int, seed: int, spread: float = 0.5) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    ca = rng.normal(size=(n, 3)) + [0, 0, 6]
    cb = ca + rng.normal(scale=spread, size=(n, 3))
    da = rng.uniform(0.2, 2.0, (n, 3))
    db = rng.uniform(0.2, 2.0, (n, 3))
    Ra = Rotation.random(n, random_state=seed).as_matrix()
    Rb = Rotation.random(n, random_state=seed + 1000).as_matrix()
    return ca, da, Ra, cb, db, Rb


def _halfspaces(c: np.ndarray, d: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    axes, half = R.T, 0.5 * local_extents(d)
    return np.concatenate([axes, -axes]), np.concatenate([axes @ c + half, -(axes @ c) + half])


def _reference_volume(ca, da, Ra, cb, db, Rb) -> float:
    """Intersection volume via scipy (Chebyshev centre by LP, qhull half-space intersection)."""
    na, oa = _halfspaces(ca, da, Ra)
    nb, ob = _halfspaces(cb, db, Rb)
    A, b = np.concatenate([na, nb]), np.concatenate([oa, ob])
    res = linprog(
        np.r_[0, 0, 0, -1.0], A_ub=np.c_[A, np.ones(len(A))], b_ub=b, bounds=[(None, None)] * 3 + [(0, None)]
    )
    if res.status != 0 or res.x[3] < 1e-7:
        return 0.0
    pts = HalfspaceIntersection(np.c_[A, -b], res.x[:3]).intersections
    return float(ConvexHull(pts).volume)


# ----------------------------------------------------------------------------------------- 2D


def test_iou_2d_values() -> None:
    a = np.array([0.0, 0.0, 10.0, 10.0])
    assert iou_2d(a, a) == 1.0
    np.testing.assert_allclose(iou_2d(a, [5.0, 0.0, 15.0, 10.0]), 50.0 / 150.0)
    assert iou_2d(a, [10.0, 0.0, 20.0, 10.0]) == 0.0  # touching
    assert iou_2d(a, [20.0, 20.0, 30.0, 30.0]) == 0.0
    np.testing.assert_allclose(iou_2d(a, [2.0, 2.0, 4.0, 4.0]), 4.0 / 100.0)
    assert iou_2d([1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]) == 0.0  # no area: defined as 0


def test_giou_2d_values() -> None:
    a = np.array([0.0, 0.0, 10.0, 10.0])
    assert giou_2d(a, a) == 1.0
    # Disjoint: IoU 0, hull 30 x 10, union 200 -> -(300 - 200) / 300.
    np.testing.assert_allclose(giou_2d(a, [20.0, 0.0, 30.0, 10.0]), -1.0 / 3.0)
    b = np.array([5.0, 5.0, 15.0, 15.0])
    union = 175.0
    np.testing.assert_allclose(giou_2d(a, b), 25.0 / union - (225.0 - union) / 225.0)
    assert np.all(giou_2d(a, b) <= iou_2d(a, b))


def test_iou_2d_broadcast_and_matrix() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (7, 2))
    a = np.concatenate([xy, xy + rng.uniform(1, 50, (7, 2))], -1)
    xy = rng.uniform(0, 100, (5, 2))
    b = np.concatenate([xy, xy + rng.uniform(1, 50, (5, 2))], -1)
    m = iou_2d_matrix(a, b)
    assert m.shape == (7, 5)
    for i in range(7):
        for j in range(5):
            np.testing.assert_allclose(m[i, j], iou_2d(a[i], b[j]))
            np.testing.assert_allclose(m[i, j], iou_2d(b[j], a[i]))
    assert giou_2d(a[:, None], b[None]).shape == (7, 5)
    assert iou_2d(a[None], a[:, None]).shape == (7, 7)


# ----------------------------------------------------------------------------------------- 3D


def test_iou_3d_hand_cases() -> None:
    assert abs(iou_3d(O3, ONE, I3, O3, ONE, I3) - 1.0) < 1e-8
    assert iou_3d(O3, ONE, I3, [3.0, 0, 0], ONE, I3) == 0.0
    np.testing.assert_allclose(iou_3d(O3, ONE, I3, [0.5, 0, 0], ONE, I3), 1.0 / 3.0, atol=1e-8)
    np.testing.assert_allclose(iou_3d(O3, ONE, I3, [0.5, 0.5, 0.5], ONE, I3), 0.125 / 1.875, atol=1e-8)
    # Touching at a face, an edge, a corner: no volume.
    for offset in ([1.0, 0, 0], [1.0, 1.0, 0], [1.0, 1.0, 1.0], [0, 0, -1.0]):
        assert abs(float(iou_3d(O3, ONE, I3, offset, ONE, I3))) < 1e-9
    # A unit cube and the same cube turned 45° about y: a regular-octagon prism of area 2(√2 - 1).
    inter = 2.0 * (np.sqrt(2.0) - 1.0)
    np.testing.assert_allclose(iou_3d(O3, ONE, I3, O3, ONE, rot_y(np.pi / 4)), inter / (2 - inter), atol=1e-8)
    # A 45°-turned unit cube inside a 2 x 2 x 2 box (its half-diagonal √2/2 < 1).
    np.testing.assert_allclose(
        iou_3d(O3, 2 * ONE, I3, [0.1, 0.2, 0], ONE, rot_y(np.pi / 4)), 1 / 8, atol=1e-8
    )
    # Contained box with a full 3D rotation: the volume ratio.
    R = Rotation.from_euler("xyz", [0.3, -0.7, 1.1]).as_matrix()
    dims_small = np.array([0.3, 0.5, 0.4])
    np.testing.assert_allclose(
        iou_3d([0.0, 0.0, 5.0], [3.0, 2.0, 4.0], I3, [0.2, -0.1, 5.3], dims_small, R),
        np.prod(dims_small) / 24.0,
        atol=1e-10,
    )
    # Degenerate boxes have no volume and no IoU.
    assert iou_3d(O3, [0.0, 1, 1], I3, O3, ONE, I3) == 0.0


def test_iou_3d_matches_exact_reference() -> None:
    pairs = _random_pairs(120, seed=1)
    got = intersection_volume_3d(*pairs)
    ref = np.array([_reference_volume(*(x[i] for x in pairs)) for i in range(120)])
    assert (ref > 0).mean() > 0.5
    np.testing.assert_allclose(got, ref, atol=1e-7)


def test_iou_3d_monte_carlo() -> None:
    ca, da, Ra, cb, db, Rb = _random_pairs(8, seed=2, spread=0.4)
    got = iou_3d(ca, da, Ra, cb, db, Rb)
    rng = np.random.default_rng(5)
    n = 200_000
    for i in range(8):
        local = (rng.random((n, 3)) - 0.5) * local_extents(da[i])
        p = local @ Ra[i].T + ca[i]
        in_b = np.all(np.abs((p - cb[i]) @ Rb[i]) <= 0.5 * local_extents(db[i]), axis=1)
        inter = in_b.mean() * box_volume(da[i])
        mc = inter / (box_volume(da[i]) + box_volume(db[i]) - inter)
        assert abs(got[i] - mc) < 0.01, (i, got[i], mc)


def test_iou_3d_symmetry_and_invariances() -> None:
    ca, da, Ra, cb, db, Rb = _random_pairs(200, seed=3)
    ab = iou_3d(ca, da, Ra, cb, db, Rb)
    np.testing.assert_allclose(iou_3d(cb, db, Rb, ca, da, Ra), ab, atol=1e-9)
    assert np.all((ab >= 0) & (ab <= 1)) and (ab > 0).mean() > 0.5
    # Same cuboids, different parametrisations.
    da_c, Ra_c = canonicalize(da, Ra)
    db_c, Rb_c = canonicalize(db, Rb)
    np.testing.assert_allclose(iou_3d(ca, da_c, Ra_c, cb, db_c, Rb_c), ab, atol=1e-9)
    flip_xz = np.diag([-1.0, 1.0, -1.0])
    flip_xy = np.diag([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(iou_3d(ca, da, Ra @ flip_xz, cb, db, Rb @ flip_xy), ab, atol=1e-9)
    # Rigid motion of both boxes.
    G = Rotation.from_euler("zyx", [0.4, 1.2, -0.3]).as_matrix()
    t = np.array([3.0, -1.0, 20.0])
    np.testing.assert_allclose(iou_3d(ca @ G.T + t, da, G @ Ra, cb @ G.T + t, db, G @ Rb), ab, atol=1e-9)
    # Scaling both boxes by the same factor.
    np.testing.assert_allclose(iou_3d(ca * 7, da * 7, Ra, cb * 7, db * 7, Rb), ab, atol=1e-9)


def test_iou_3d_nearly_coplanar_and_float32_noise() -> None:
    ca, da, Ra, _, _, _ = _random_pairs(50, seed=4)
    noisy = [x.astype(np.float32).astype(np.float64) for x in (ca + 1e-7, da, Ra)]
    np.testing.assert_allclose(iou_3d(ca, da, Ra, *noisy), 1.0, atol=1e-5)
    # Same-size boxes sharing 4 face planes, shifted along one local axis.
    shift = 0.3 * local_extents(da)[:, 0:1] * Ra[:, :, 0]
    np.testing.assert_allclose(iou_3d(ca, da, Ra, ca + shift, da, Ra), 0.7 / 1.3, atol=1e-8)


def test_iou_3d_broadcast() -> None:
    ca, da, Ra, cb, db, Rb = _random_pairs(12, seed=6)
    flat = iou_3d(ca, da, Ra, cb, db, Rb)
    shaped = iou_3d(
        ca.reshape(3, 4, 3),
        da.reshape(3, 4, 3),
        Ra.reshape(3, 4, 3, 3),
        cb.reshape(3, 4, 3),
        db.reshape(3, 4, 3),
        Rb.reshape(3, 4, 3, 3),
    )
    assert shaped.shape == (3, 4)
    np.testing.assert_allclose(shaped.ravel(), flat)
    one_vs_many = iou_3d(ca[0], da[0], Ra[0], cb, db, Rb)
    assert one_vs_many.shape == (12,)
    assert np.ndim(iou_3d(O3, ONE, I3, O3, ONE, I3)) == 0


def test_iou_3d_matrix_matches_pairs() -> None:
    rng = np.random.default_rng(7)
    n, m = 40, 30
    ca = rng.uniform(-5, 5, (n, 3))
    cb = np.concatenate([ca[:20] + rng.normal(scale=0.3, size=(20, 3)), rng.uniform(-5, 5, (10, 3))])
    da, db = rng.uniform(0.3, 2, (n, 3)), rng.uniform(0.3, 2, (m, 3))
    Ra = Rotation.random(n, random_state=8).as_matrix()
    Rb = rot_y(rng.uniform(-np.pi, np.pi, m))
    mat = iou_3d_matrix(ca, da, Ra, cb, db, Rb)
    assert mat.shape == (n, m)
    ii, jj = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    full = iou_3d(ca[ii], da[ii], Ra[ii], cb[jj], db[jj], Rb[jj])
    np.testing.assert_allclose(mat, full, atol=1e-12)
    assert (mat > 0).sum() >= 20
    assert iou_3d_matrix(ca[:0], da[:0], Ra[:0], cb, db, Rb).shape == (0, m)


@pytest.mark.parametrize("angle", [1e-9, 1e-6, 1e-3])
def test_iou_3d_small_rotations_continuous(angle: float) -> None:
    R = Rotation.from_euler("xyz", [angle, angle, -angle]).as_matrix()
    got = float(iou_3d(O3, ONE, I3, [0.5, 0.0, 0.0], ONE, R))
    assert abs(got - 1.0 / 3.0) < 5 * angle + 1e-8
