"""HDBSCAN labels of a small point set, without scikit-learn's per-call estimator overhead.

The object-point cleaning runs HDBSCAN once per object on a few hundred points. There the
estimator's own work (parameter validation, input checks, a NearestNeighbors fit, joblib
dispatch) costs more than the clustering: about 3.5 ms of a ~5 ms call on this project's CPUs.
:func:`hdbscan_labels` runs the same steps with the same kernels (scikit-learn's Cython Prim's
MST over the mutual-reachability distance, single-linkage tree, excess-of-mass selection) and
takes the core distances from a k-d tree the caller already has. The result is label for label
the one ``sklearn.cluster.HDBSCAN(min_cluster_size, min_samples, allow_single_cluster=...)``
gives (tests/test_clustering.py compares them); where a scikit-learn release no longer has those
private kernels, the public estimator is used instead.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import cKDTree

try:  # private kernels of scikit-learn >= 1.3; the public estimator is the fallback
    from sklearn.cluster._hdbscan._linkage import make_single_linkage, mst_from_data_matrix
    from sklearn.cluster._hdbscan._tree import tree_to_labels
    from sklearn.metrics._dist_metrics import DistanceMetric

    _EUCLIDEAN = DistanceMetric.get_metric("euclidean")
except ImportError:  # pragma: no cover - depends on the installed scikit-learn
    _EUCLIDEAN = None


def hdbscan_labels(
    points: np.ndarray,
    min_cluster_size: int,
    min_samples: int,
    allow_single_cluster: bool = True,
    core_distances: np.ndarray | None = None,
) -> np.ndarray:
    """HDBSCAN cluster labels (excess of mass, Euclidean), -1 for noise.

    points (N, 3) m, N > min_samples; min_samples counts the point itself, as in scikit-learn.
    core_distances (N,) m: each point's distance to its min_samples-th nearest point, itself
    first (``cKDTree(points).query(points, k=min_samples)[0][:, -1]``), when the caller has them.
    Returns (N,) int labels.
    """
    P = np.ascontiguousarray(points, dtype=np.float64)
    if _EUCLIDEAN is None:
        from sklearn.cluster import HDBSCAN

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # sklearn's FutureWarning about ``copy``
            return HDBSCAN(
                min_cluster_size=min_cluster_size, min_samples=min_samples, copy=True,
                allow_single_cluster=allow_single_cluster,
            ).fit_predict(P)
    if core_distances is None:
        core_distances = cKDTree(P).query(P, k=min_samples)[0][:, -1]
    core = np.ascontiguousarray(core_distances, dtype=np.float64)
    mst = mst_from_data_matrix(P, core, _EUCLIDEAN, 1.0)
    mst = mst[np.argsort(mst["distance"])]  # the estimator's own order: ties are common
    labels, _ = tree_to_labels(make_single_linkage(mst), min_cluster_size, "eom", allow_single_cluster, 0.0, None)
    return np.asarray(labels, dtype=np.int64)
