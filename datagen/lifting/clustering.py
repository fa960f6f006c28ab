"""HDBSCAN labels of a small point set, label for label scikit-learn's, at a third of the cost.

The object-point cleaning runs HDBSCAN once per object on a few hundred points, where
``sklearn.cluster.HDBSCAN`` spends most of its ~5 ms outside the clustering: parameter and input
checks, a NearestNeighbors fit with joblib dispatch, and, when one cluster spans the set (the usual
case for one object), a labelling loop that scans the whole condensed tree once per point.
:func:`hdbscan_labels` takes the core distances from a k-d tree the caller already has, builds
the minimum spanning tree of the mutual-reachability distance and its single-linkage tree with
scikit-learn's own Cython kernels, and then condenses the tree, selects clusters by excess of
mass and labels points here, in one pass each, in the same order and with the same arithmetic
as scikit-learn (so ties and float sums come out the same). tests/test_clustering.py checks the
labels against ``HDBSCAN(min_cluster_size, min_samples, allow_single_cluster=...)``.

Private kernels can change between releases without notice, so the fast path runs only on the
scikit-learn releases it was tested on (``FAST_PATH_SKLEARN``, the same upper bound as the
pin in pyproject.toml); elsewhere, and once importing or running the fast path has raised anything
at all (a RuntimeWarning says what, once per process), the public estimator gives the labels.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import cKDTree

# [lowest, highest) scikit-learn release (major.minor) whose private kernels the fast path was checked
# against (tests/test_clustering.py). pyproject.toml pins scikit-learn below the same upper bound.
FAST_PATH_SKLEARN = ((1, 9), (1, 10))


def _release(version: str) -> tuple[int, int] | None:
    """(major, minor) of a version string such as '1.9.1' or '1.10.dev0'; None when unparsable."""
    parts = version.split(".")
    try:
        return int(parts[0]), int("".join(ch for ch in parts[1] if ch.isdigit()) or "x")
    except (IndexError, ValueError):
        return None


def _load_fast_path() -> tuple[object | None, str | None]:
    """(the private kernels, None), or (None, why the public estimator is used instead)."""
    import sklearn

    release = _release(sklearn.__version__)
    lo, hi = FAST_PATH_SKLEARN
    if release is None or not lo <= release < hi:
        return None, (f"scikit-learn {sklearn.__version__} is outside the range the HDBSCAN fast path was tested on "
                      f"({lo[0]}.{lo[1]} <= version < {hi[0]}.{hi[1]})")
    try:
        from sklearn.cluster._hdbscan import _linkage
        from sklearn.metrics._dist_metrics import DistanceMetric

        kernels = (_linkage.mst_from_data_matrix, _linkage.make_single_linkage,
                   DistanceMetric.get_metric("euclidean"))
    except Exception as e:  # noqa: BLE001 - any failure of a private API means: use the public one
        why = f"scikit-learn's private HDBSCAN kernels failed to load ({type(e).__name__}: {e})"
        warnings.warn(f"{why}; using sklearn.cluster.HDBSCAN (the same labels, slower)", RuntimeWarning, stacklevel=2)
        return None, why
    return kernels, None


# The kernels, or None; and why not (outside the tested range: silently; a failure: warned once).
# Loaded at the first clustering, not at import: importing scikit-learn takes 1-3 s, and every stage's
# worker imports this module (through the stages' entry points) while only the candidates stage clusters.
_NOT_LOADED = object()
_FAST: object = _NOT_LOADED
FAST_PATH_OFF_REASON: str | None = None


def fast_kernels() -> object | None:
    """The fast path's kernels (loaded on the first call), or None when the public estimator is used."""
    global _FAST, FAST_PATH_OFF_REASON
    if _FAST is _NOT_LOADED:
        _FAST, FAST_PATH_OFF_REASON = _load_fast_path()
    return _FAST


def _fall_back(why: str) -> None:
    """Turn the fast path off for this process after a failure, with one warning."""
    global _FAST, FAST_PATH_OFF_REASON
    _FAST, FAST_PATH_OFF_REASON = None, why
    warnings.warn(f"{why}; using sklearn.cluster.HDBSCAN from now on (the same labels, slower)", RuntimeWarning,
                  stacklevel=3)


def _public_labels(P: np.ndarray, min_cluster_size: int, min_samples: int, allow_single_cluster: bool) -> np.ndarray:
    from sklearn.cluster import HDBSCAN

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sklearn's FutureWarning about ``copy``
        return HDBSCAN(
            min_cluster_size=min_cluster_size, min_samples=min_samples, copy=True,
            allow_single_cluster=allow_single_cluster,
        ).fit_predict(P)


def hdbscan_labels(
    points: np.ndarray,
    min_cluster_size: int,
    min_samples: int,
    allow_single_cluster: bool = True,
    core_distances: np.ndarray | None = None,
) -> np.ndarray:
    """HDBSCAN cluster labels (excess of mass, Euclidean), -1 for noise.

    points (N, 3) m, N > min_samples; min_cluster_size >= 2; min_samples counts the point itself,
    as in scikit-learn. core_distances (N,) m: each point's distance to its min_samples-th nearest
    point, itself first (``cKDTree(points).query(points, k=min_samples)[0][:, -1]``), when the
    caller has them. Returns (N,) int labels, numbered as scikit-learn numbers them.
    """
    P = np.ascontiguousarray(points, dtype=np.float64)
    if min_cluster_size < 2:
        raise ValueError(f"min_cluster_size must be >= 2, got {min_cluster_size}")
    if fast_kernels() is not None:
        try:
            return _fast_labels(P, min_cluster_size, min_samples, allow_single_cluster, core_distances)
        except Exception as e:  # noqa: BLE001 - a changed private kernel, whatever it raises
            _fall_back(f"the HDBSCAN fast path failed ({type(e).__name__}: {e})")
    return _public_labels(P, min_cluster_size, min_samples, allow_single_cluster)


def _fast_labels(P: np.ndarray, min_cluster_size: int, min_samples: int, allow_single_cluster: bool,
                 core_distances: np.ndarray | None) -> np.ndarray:
    """The fast path: scikit-learn's private MST and single-linkage kernels, then condense and label here."""
    mst_from_data_matrix, make_single_linkage, euclidean = _FAST  # type: ignore[misc]
    if core_distances is None:
        core_distances = cKDTree(P).query(P, k=min_samples)[0][:, -1]
    core = np.ascontiguousarray(core_distances, dtype=np.float64)
    mst = mst_from_data_matrix(P, core, euclidean, 1.0)
    mst = mst[np.argsort(mst["distance"])]  # the estimator's own order: ties are common
    tree = condense_tree(make_single_linkage(mst), min_cluster_size)
    return excess_of_mass_labels(*tree, P.shape[0], allow_single_cluster)


def condense_tree(
    single_linkage: np.ndarray, min_cluster_size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """HDBSCAN's condensed tree of a single-linkage tree (scipy hierarchy format).

    single_linkage (N - 1,) records with left_node, right_node, value (distance), cluster_size;
    node N + i is formed by row i. Walking down from the root breadth-first: a split into two
    children of >= min_cluster_size points makes two new clusters; a smaller child's points fall
    out of the current cluster at lambda = 1 / distance. Clusters are numbered N (the root), N + 1,
    ... in that walk's order and rows come in it, exactly as scikit-learn's ``_condense_tree``.
    Returns (parent, child, lambda, child_size) arrays, one row per point falling out and per
    new cluster.
    """
    left = single_linkage["left_node"].tolist()
    right = single_linkage["right_node"].tolist()
    dist = single_linkage["value"].tolist()
    size = single_linkage["cluster_size"].tolist()
    n = len(left) + 1
    root = 2 * n - 2
    relabel = {root: n}
    next_label = n + 1
    parent: list[int] = []
    child: list[int] = []
    lam: list[float] = []
    child_size: list[int] = []

    def fall_out(sub_root: int, cluster: int, lambda_value: float) -> None:
        if sub_root < n:  # one point, the most common case
            parent.append(cluster)
            child.append(sub_root)
            lam.append(lambda_value)
            child_size.append(1)
            return
        queue, j = [sub_root], 0
        while j < len(queue):
            node = queue[j]
            j += 1
            if node >= n:
                queue += (left[node - n], right[node - n])
            else:
                parent.append(cluster)
                child.append(node)
                lam.append(lambda_value)
                child_size.append(1)

    # Only nodes of clusters are queued: the breadth-first order among them is the full walk's.
    queue, j = [root], 0
    while j < len(queue):
        node = queue[j]
        j += 1
        a, b, d = left[node - n], right[node - n], dist[node - n]
        lambda_value = 1.0 / d if d > 0.0 else np.inf
        size_a = size[a - n] if a >= n else 1
        size_b = size[b - n] if b >= n else 1
        cluster = relabel[node]
        if size_a >= min_cluster_size and size_b >= min_cluster_size:
            for sub, sub_size in ((a, size_a), (b, size_b)):
                relabel[sub] = next_label
                parent.append(cluster)
                child.append(next_label)
                lam.append(lambda_value)
                child_size.append(sub_size)
                next_label += 1
                queue.append(sub)
        elif size_a < min_cluster_size and size_b < min_cluster_size:
            fall_out(a, cluster, lambda_value)
            fall_out(b, cluster, lambda_value)
        else:
            big, small = (b, a) if size_a < min_cluster_size else (a, b)
            relabel[big] = cluster
            fall_out(small, cluster, lambda_value)
            queue.append(big)
    return (np.asarray(parent, dtype=np.intp), np.asarray(child, dtype=np.intp),
            np.asarray(lam, dtype=np.float64), np.asarray(child_size, dtype=np.intp))


def excess_of_mass_labels(
    parent: np.ndarray, child: np.ndarray, lam: np.ndarray, child_size: np.ndarray, n_points: int,
    allow_single_cluster: bool = True,
) -> np.ndarray:
    """Flat labels from a condensed tree (:func:`condense_tree`) by excess of mass.

    A cluster's stability is the sum over its rows of (lambda - its birth lambda) x size; from the
    leaves up, a cluster is kept when its stability is at least its children's summed (which then
    stand for it upwards), else its children's selection stands. The root takes part only with
    allow_single_cluster. A point's label is its nearest selected ancestor cluster's, numbered in
    cluster order, or -1. When the root is the one selected cluster, a point joins it only if it
    falls out at the largest lambda of the root's rows (scikit-learn's rule, kept so labels agree).
    Returns (n_points,) int labels.
    """
    root = n_points
    n_clusters = int(parent.max()) - root + 1 if parent.size else 1
    births = np.full(max(int(child.max(initial=root)), root) + 1, np.nan)
    births[child] = lam
    births[root] = 0.0
    with np.errstate(invalid="ignore"):  # inf - inf where duplicate points give lambda = inf
        contribution = (lam - births[parent]) * child_size
    # bincount adds in row order, as scikit-learn's loop does: the same floats, the same ties.
    stability = np.bincount(parent - root, weights=contribution, minlength=n_clusters).tolist()
    is_cluster_row = child_size > 1
    c_parent = (parent[is_cluster_row] - root).tolist()
    c_child = (child[is_cluster_row] - root).tolist()
    children: list[list[int]] = [[] for _ in range(n_clusters)]
    up = [-1] * n_clusters
    for a, b in zip(c_parent, c_child, strict=True):
        children[a].append(b)
        up[b] = a
    # Children are numbered after their parents, so descending ids visit the leaves first.
    candidates = list(range(n_clusters - 1, -1 if allow_single_cluster else 0, -1))
    selected = [False] * n_clusters
    for k in candidates:
        selected[k] = True
    for k in candidates:
        below = float(np.sum([stability[c] for c in children[k]])) if children[k] else 0.0
        if below > stability[k]:
            selected[k] = False
            stability[k] = below
        else:
            stack = list(children[k])
            while stack:
                c = stack.pop()
                selected[c] = False
                stack += children[c]
    number = {k: i for i, k in enumerate(k for k in range(n_clusters) if selected[k])}
    ancestor = [-1] * n_clusters  # nearest selected cluster at or above each cluster, -1 none
    for k in range(n_clusters):
        ancestor[k] = k if selected[k] else (ancestor[up[k]] if up[k] >= 0 else -1)
    label_of_cluster = np.array([number.get(a, -1) for a in ancestor], dtype=np.intp)
    rows = ~is_cluster_row
    home = parent[rows] - root
    point_labels = label_of_cluster[home]
    if len(number) == 1 and allow_single_cluster and selected[0]:
        at_root = np.asarray(ancestor, dtype=np.intp)[home] == 0
        joins = lam[rows] >= lam[parent == root].max()
        point_labels = np.where(at_root & ~joins, -1, point_labels)
    labels = np.full(n_points, -1, dtype=np.intp)
    labels[child[rows]] = point_labels
    return labels
