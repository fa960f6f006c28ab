"""hdbscan_labels gives scikit-learn's HDBSCAN labels, label for label."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree
from sklearn.cluster import HDBSCAN

from datagen.lifting.clustering import hdbscan_labels


def _reference(points: np.ndarray, min_cluster_size: int, min_samples: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return HDBSCAN(min_cluster_size=min_cluster_size, min_samples=min_samples, copy=True,
                       allow_single_cluster=True).fit_predict(points)


def _blobs(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 4))
    n = int(rng.integers(30, 400)) // k
    return np.concatenate([rng.normal(rng.uniform(-2, 2, 3), rng.uniform(0.05, 0.4), (n, 3)) for _ in range(k)])


def _depth_grid(seed: int) -> np.ndarray:
    """Back-projected-like points: a regular pixel grid on two planes, so many distances tie."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(14), np.arange(14))
    front = np.column_stack([u.ravel() * 0.02, v.ravel() * 0.02, np.full(u.size, 2.0)])
    back = np.column_stack([u.ravel()[:60] * 0.03 + 0.5, v.ravel()[:60] * 0.03, np.full(60, 3.0)])
    pts = np.concatenate([front, back])
    return pts if seed % 2 == 0 else pts + rng.normal(0, 0.002, pts.shape)


@pytest.mark.parametrize("seed", range(12))
def test_labels_match_sklearn_on_blobs(seed: int) -> None:
    P = _blobs(seed)
    mcs, ms = max(5, round(0.05 * len(P))), 8
    ours = hdbscan_labels(P, mcs, ms)
    ref = _reference(P, mcs, ms)
    assert np.array_equal(ours, ref)
    assert len(set(ours.tolist()) - {-1}) >= 1


@pytest.mark.parametrize("seed", range(4))
def test_labels_match_sklearn_on_grids_with_tied_distances(seed: int) -> None:
    P = _depth_grid(seed)
    ours = hdbscan_labels(P, 12, 8, core_distances=cKDTree(P).query(P, k=8)[0][:, -1])
    assert np.array_equal(ours, _reference(P, 12, 8))
    # the two planes, 1 m apart, are two clusters
    assert len(set(ours[:196].tolist()) & set(ours[196:].tolist()) - {-1}) == 0
