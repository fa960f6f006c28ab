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


def _object_and_wall(seed: int) -> np.ndarray:
    """Like a box-only object cloud: two faces of a box on a pixel grid, noisy depth, some of the
    wall behind and a few duplicated pixels (zero distances, lambda = inf)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(1.5, 5.0)
    u, v = np.meshgrid(np.linspace(-0.3, 0.3, 16), np.linspace(-0.3, 0.3, 16))
    front = np.column_stack([u.ravel(), v.ravel(), np.full(u.size, z)])
    side = np.column_stack([np.full(u.size // 2, 0.3), v.ravel()[::2], z + (u.ravel()[::2] + 0.3)])
    wall = np.column_stack([rng.uniform(-0.6, 0.6, 80), rng.uniform(-0.6, 0.6, 80), np.full(80, z + 1.2)])
    pts = np.concatenate([front, side, wall])
    pts[:, 2] += rng.normal(0, 0.004 * z, len(pts))
    return np.concatenate([pts, pts[:5]])


@pytest.mark.parametrize("seed", range(8))
def test_labels_match_sklearn_on_object_clouds(seed: int) -> None:
    P = _object_and_wall(seed)
    mcs = max(5, round(0.05 * len(P)))
    ours = hdbscan_labels(P, mcs, 8)
    assert np.array_equal(ours, _reference(P, mcs, 8))


def test_min_cluster_size_below_two_is_refused() -> None:
    with pytest.raises(ValueError, match="min_cluster_size must be >= 2"):
        hdbscan_labels(_blobs(0), 1, 8)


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


# -- the fast path's guard: the tested scikit-learn range, and the public estimator on any error ------
def test_fast_path_is_used_on_the_installed_scikit_learn():
    """The label tests above check the fast path itself, not the fallback, wherever it is supported."""
    import sklearn

    from datagen.lifting import clustering

    release = clustering._release(sklearn.__version__)
    lo, hi = clustering.FAST_PATH_SKLEARN
    if not lo <= release < hi:
        pytest.skip(f"scikit-learn {sklearn.__version__} is outside the fast path's tested range")
    assert clustering.fast_kernels() is not None, clustering.FAST_PATH_OFF_REASON


@pytest.mark.parametrize("error", [TypeError("mst_from_data_matrix() takes 3 arguments"), AttributeError("dtype"),
                                   RuntimeError("kernel changed")])
def test_any_error_of_the_fast_path_falls_back_to_the_public_estimator(monkeypatch, error):
    from datagen.lifting import clustering

    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(clustering, "_FAST", (broken, broken, None))
    monkeypatch.setattr(clustering, "FAST_PATH_OFF_REASON", None)
    P = _object_and_wall(3)
    mcs = max(5, round(0.05 * len(P)))
    with pytest.warns(RuntimeWarning, match=type(error).__name__):
        labels = hdbscan_labels(P, mcs, 8)
    assert np.array_equal(labels, _reference(P, mcs, 8))
    assert clustering._FAST is None and type(error).__name__ in clustering.FAST_PATH_OFF_REASON


@pytest.mark.parametrize("version", ["1.10.0", "2.0.1", "1.3.2", "nightly"])
def test_outside_the_tested_range_the_public_estimator_is_used(monkeypatch, version):
    import sklearn

    from datagen.lifting import clustering

    monkeypatch.setattr(sklearn, "__version__", version)
    kernels, why = clustering._load_fast_path()
    assert kernels is None and version in why and "outside" in why


def test_pyproject_pins_scikit_learn_below_the_fast_paths_tested_bound():
    import re
    import tomllib
    from pathlib import Path

    from datagen.lifting.clustering import FAST_PATH_SKLEARN

    deps = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    spec = next(d for d in deps["dependencies"] if d.startswith("scikit-learn"))
    upper = re.search(r"<\s*([0-9.]+)", spec)
    assert upper, f"scikit-learn is not pinned below a tested release: {spec!r}"
    assert tuple(int(x) for x in upper.group(1).split(".")[:2]) == FAST_PATH_SKLEARN[1]
