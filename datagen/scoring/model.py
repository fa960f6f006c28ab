"""The geometric scorer's model: one multinomial logistic regression per graded criterion.

Fitting (``datagen scorer fit``, :func:`fit_model`) needs scikit-learn and workspaces with ground truth
(``datagen synth`` ingests, Omni3D ingests): every final candidate with a GT box is one training row,
its features from :mod:`datagen.scoring.features`, its labels from its error against GT by the bins
of :mod:`datagen.scoring.labels`. Features are standardised; each criterion gets
``LogisticRegression`` (lbfgs, L2, ``C``, balanced class weights so rare bad boxes count). A criterion
whose training labels have one class has nothing to learn from: ``tilt`` then bins its direct
measurement (``tilt_deg``, the angle between the box's up axis and gravity) with the label bins
(synthetic scenes' boxes are all upright, so this is what the shipped model does); any other such
criterion is that constant.

The model is a small JSON file (no pickle: it loads with numpy alone, on any scikit-learn version):
feature names, standardisation, per criterion the classes, coefficients and intercepts, and a
``training`` record with the SHA-256 of the training matrix and labels (``data_hash``), the
workspaces, row and label counts, and the versions. A sub-score is the class of highest
probability; the reply keeps the expected value per criterion too (used to order ties).

``category`` is not learnt (geometry cannot see what an object is): 1, unless the box's size is
ruled out by the category's prior altogether: its ``size_absolute`` deviation factor (the worst
axis's ``max(x / max, min / x)``) above ``category_size_factor`` (default 5) gives 0.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from datagen.evaluation.candidates import EVAL_SQL, _np
from datagen.scoring.features import BASE_FEATURES, compute_features, feature_matrix
from datagen.scoring.labels import BINS, CRITERIA, GRADED, box_errors, label_of, labels_from_errors
from datagen.store import Workspace

MODEL_VERSION = 1
DEFAULT_MODEL_PATH = Path(__file__).with_name("geometric_default.json")
CATEGORY_SIZE_FACTOR = 5.0
# Criteria with a direct measurement in the label's own unit: used when the training set has one class.
RULE_FEATURES = {"tilt": "tilt_deg"}


@dataclass
class CriterionModel:
    classes: list[int]
    coef: np.ndarray  # (n_classes, n_features) or (1, n_features) for two classes
    intercept: np.ndarray
    # A direct measurement binned like the labels, used where the training labels had one class
    # (tilt on synthetic scenes, whose boxes are all upright): the feature's name, or None.
    rule_feature: str | None = None

    def proba(self, Z: np.ndarray) -> np.ndarray:
        """(n, n_features) standardised -> (n, n_classes) probabilities."""
        if len(self.classes) == 1:
            return np.ones((len(Z), 1))
        logit = Z @ self.coef.T + self.intercept
        if len(self.classes) == 2:
            p1 = 1.0 / (1.0 + np.exp(-np.clip(logit[:, 0], -50, 50)))
            return np.stack([1 - p1, p1], axis=1)
        logit = logit - logit.max(axis=1, keepdims=True)
        e = np.exp(logit)
        return e / e.sum(axis=1, keepdims=True)


@dataclass
class GeometricModel:
    features: list[str]
    mean: np.ndarray
    scale: np.ndarray
    criteria: dict[str, CriterionModel]
    training: dict[str, Any] = field(default_factory=dict)
    category_size_factor: float = CATEGORY_SIZE_FACTOR

    # -- storage --------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {
            "kind": "datagen.scorer.geometric", "version": MODEL_VERSION, "features": self.features,
            "mean": self.mean.tolist(), "scale": self.scale.tolist(),
            "category_size_factor": self.category_size_factor,
            "criteria": {c: {"classes": m.classes, "coef": m.coef.tolist(), "intercept": m.intercept.tolist(),
                             "rule_feature": m.rule_feature} for c, m in self.criteria.items()},
            "training": self.training,
        }

    def save(self, path: Path | str) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path | str | None = None) -> GeometricModel:
        """A model file (default: the shipped one); a clear error naming the file when it is not one."""
        path = Path(path) if path else DEFAULT_MODEL_PATH
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: not a readable geometric scorer model ({e})") from e
        if d.get("kind") != "datagen.scorer.geometric" or d.get("version") != MODEL_VERSION:
            raise ValueError(f"{path}: not a geometric scorer model of version {MODEL_VERSION} "
                             f"(kind {d.get('kind')!r}, version {d.get('version')!r})")
        missing = [c for c in GRADED if c not in d["criteria"]]
        if missing:
            raise ValueError(f"{path}: model lacks criteria {missing}")
        crit = {c: CriterionModel([int(k) for k in m["classes"]], np.asarray(m["coef"], np.float64),
                                  np.asarray(m["intercept"], np.float64), m.get("rule_feature"))
                for c, m in d["criteria"].items()}
        return cls(list(d["features"]), np.asarray(d["mean"], np.float64), np.asarray(d["scale"], np.float64),
                   crit, d.get("training", {}), float(d.get("category_size_factor", CATEGORY_SIZE_FACTOR)))

    @property
    def data_hash(self) -> str:
        return str(self.training.get("data_hash", ""))

    @property
    def name(self) -> str:
        """What ``candidate_scores.model`` records: ``geometric:<first 12 of the data hash>``."""
        return f"geometric:{self.data_hash[:12]}"

    # -- prediction -----------------------------------------------------------------------------
    def predict(self, feats: dict[str, np.ndarray], generators: np.ndarray) -> dict[str, np.ndarray]:
        """Sub-scores (n,) int per criterion, ``total``, and ``expected_<c>`` (n,) float per graded one."""
        X = feature_matrix(feats, generators, self.features)
        Z = (X - self.mean) / self.scale
        out: dict[str, np.ndarray] = {}
        for c in GRADED:
            m = self.criteria[c]
            if m.rule_feature is not None:
                out[c] = label_of(c, feats[m.rule_feature])
                out[f"expected_{c}"] = out[c].astype(np.float64)
                continue
            p = m.proba(Z)
            cls = np.asarray(m.classes)
            out[c] = cls[np.argmax(p, axis=1)].astype(np.int64)
            out[f"expected_{c}"] = p @ cls.astype(np.float64)
        size_factor = np.exp(feats["size_dev"])  # the size_absolute value (1 where it has none)
        out["category"] = np.where(size_factor > self.category_size_factor, 0, 1).astype(np.int64)
        out["total"] = sum(out[c] for c in CRITERIA)
        out["expected_total"] = out["category"] + sum(out[f"expected_{c}"] for c in GRADED)
        return out


# -- training data --------------------------------------------------------------------------------
@dataclass
class TrainingSet:
    X_feats: dict[str, np.ndarray]
    generators: np.ndarray
    labels: dict[str, np.ndarray]
    iou: np.ndarray
    annotation_id: np.ndarray
    candidate_id: np.ndarray
    workspaces: list[str]


def gt_rows(ws: Workspace) -> pa.Table:
    """Final candidates with a GT box: id, annotation, and the GT (the evaluator's query)."""
    t = ws.query(EVAL_SQL)
    import pyarrow.compute as pc

    return t.filter(pc.equal(t["step"], "rotated"))


def training_set(workspaces: list[Workspace]) -> TrainingSet:
    """Features, labels and 3D IoU of every final candidate with ground truth in these workspaces."""
    from datagen.geometry.iou import iou_3d
    from datagen.scoring.features import candidate_table

    parts: list[dict[str, Any]] = []
    for ws in workspaces:
        gt = gt_rows(ws)
        if gt.num_rows == 0:
            continue
        t = candidate_table(ws, gt["candidate_id"].to_pylist())
        order = {cid: k for k, cid in enumerate(gt["candidate_id"].to_pylist())}
        idx = np.array([order[c] for c in t["candidate_id"].to_pylist()], dtype=np.int64)
        g = gt.take(pa.array(idx))
        n = g.num_rows
        c, d, R = _np(g["center_cam"], (3,)), _np(g["dimensions"], (3,)), _np(g["R_cam"], (3, 3))
        gc, gd, gR = _np(g["gt_center"], (3,)), _np(g["gt_dims"], (3,)), _np(g["gt_R"], (3, 3))
        err = box_errors(c, d, R, gc, gd, gR)
        parts.append({"feats": compute_features(ws, t), "gen": np.asarray(t["generator"].to_pylist(), dtype=object),
                      "labels": labels_from_errors(err), "iou": iou_3d(c, d, R, gc, gd, gR),
                      "ann": np.asarray([f"{ws.root}#{a}" for a in t["annotation_id"].to_pylist()], dtype=object),
                      "cid": np.asarray(t["candidate_id"].to_pylist(), dtype=object), "n": n})
    if not parts:
        raise ValueError("no final candidates with a ground-truth box in "
                         + ", ".join(str(w.root) for w in workspaces)
                         + " (fit needs workspaces ingested with 3D ground truth: synth, omni3d)")
    cat = np.concatenate
    return TrainingSet({k: cat([p["feats"][k] for p in parts]) for k in BASE_FEATURES},
                       cat([p["gen"] for p in parts]),
                       {k: cat([p["labels"][k] for p in parts]) for k in parts[0]["labels"]},
                       cat([p["iou"] for p in parts]), cat([p["ann"] for p in parts]),
                       cat([p["cid"] for p in parts]), [str(w.root) for w in workspaces])


def data_hash(X: np.ndarray, labels: dict[str, np.ndarray], names: list[str]) -> str:
    """SHA-256 of the training matrix (float32, row order as fitted), its labels and feature names."""
    h = hashlib.sha256()
    h.update(json.dumps(names).encode())
    h.update(np.ascontiguousarray(X, dtype=np.float32).tobytes())
    for c in GRADED:
        h.update(np.ascontiguousarray(labels[c], dtype=np.int8).tobytes())
    return h.hexdigest()


def fit_model(data: TrainingSet, C: float = 1.0, seeds: list[int] | None = None,
              class_weight: str | None = "balanced") -> GeometricModel:
    """Fit one classifier per graded criterion on ``data`` (needs scikit-learn)."""
    try:
        import sklearn
        from sklearn.linear_model import LogisticRegression
    except ImportError as e:  # pragma: no cover - scikit-learn is a dependency of fitting only
        raise RuntimeError("datagen scorer fit needs scikit-learn (pip install scikit-learn)") from e
    gens = sorted({str(g) for g in data.generators})
    names = list(BASE_FEATURES) + [f"gen={g}" for g in gens]
    # Rows in a fixed order (by candidate id across workspaces), so the hash and the fit are reproducible.
    order = np.lexsort((data.candidate_id.astype(str), data.annotation_id.astype(str)))
    X = feature_matrix({k: v[order] for k, v in data.X_feats.items()}, data.generators[order], names)
    labels = {k: v[order] for k, v in data.labels.items()}
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale
    crit: dict[str, CriterionModel] = {}
    for c in GRADED:
        y = labels[c]
        classes = sorted({int(v) for v in y})
        if len(classes) == 1:
            # Nothing to learn from: bin the direct measurement where there is one, else the constant.
            crit[c] = CriterionModel(classes, np.zeros((1, len(names))), np.zeros(1), RULE_FEATURES.get(c))
            continue
        clf = LogisticRegression(C=C, max_iter=5000, class_weight=class_weight)
        clf.fit(Z, y)
        crit[c] = CriterionModel([int(k) for k in clf.classes_], clf.coef_.astype(np.float64),
                                 clf.intercept_.astype(np.float64))
    counts = {c: {str(k): int((labels[c] == k).sum()) for k in (0, 1, 2)} for c in GRADED}
    training = {"data_hash": data_hash(X, labels, names), "n_candidates": int(len(X)),
                "n_annotations": int(len(set(data.annotation_id.tolist()))), "workspaces": data.workspaces,
                "label_counts": counts, "bins": {k: list(v) for k, v in BINS.items()}, "C": C,
                "class_weight": class_weight,
                "sklearn": sklearn.__version__, "generators": gens}
    if seeds is not None:
        training["synth_seeds"] = seeds
    return GeometricModel(names, mean, scale, crit, training)


def fit_workspaces(paths: list[Path | str], out: Path | str, C: float = 1.0,
                   seeds: list[int] | None = None) -> GeometricModel:
    """`datagen scorer fit`: fit on these workspaces and write the model to ``out``."""
    model = fit_model(training_set([Workspace.open(p) for p in paths]), C=C, seeds=seeds)
    model.save(out)
    return model
