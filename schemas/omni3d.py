"""The Omni3D annotation format as its loaders read it, and their ignore rules.

One definition used by the exporter (every annotation exported as valid must pass these rules) and
by the evaluator. The rules are those of Omni3D's ``is_ignore`` (cubercnn/data/datasets.py) with its
default filter settings; ``-1`` means "unknown" and never triggers a rule that tests for ``0``.

Two groups: *validity* rules (behind the camera, not valid3D, a dimension <= 0, no LiDAR / mask
support, depth error) that the evaluator applies to ground truth, and Omni3D's *training filters*
(maximum depth, minimum 2D height, truncation, visibility) that its loader adds for training data.
Each rule is one vectorised predicate; the mask is their OR and the reasons are their names.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# Omni3D / Cube R-CNN defaults (DATASETS.* in cubercnn's config).
OMNI3D_FILTER_SETTINGS: dict[str, Any] = {
    "visibility_thres": 0.33333333,
    "truncation_thres": 0.33333333,
    "min_height_thres": 0.0625,
    "max_depth": 1e8,
    "modal_2D_boxes": False,
    "trunc_2D_boxes": True,
}

IMAGE_FIELDS = ("id", "dataset_id", "file_path", "width", "height", "K", "src_90_rotate", "src_flagged")
ANNOTATION_FIELDS = (
    "id", "image_id", "category_id", "category_name", "valid3D", "bbox2D_tight", "bbox2D_proj", "bbox2D_trunc",
    "bbox3D_cam", "center_cam", "dimensions", "R_cam", "behind_camera", "visibility", "truncation",
    "segmentation_pts", "lidar_pts", "depth_error",
)
DATAGEN_ANNOTATION_FIELDS = ("ignore3D", "ignore_reasons", "human_quality", "source_model", "datagen_id")


def validity_rules(behind_camera, valid3d, dims, lidar_pts, segmentation_pts, depth_error) -> dict[str, np.ndarray]:
    """Named validity predicates over N annotations; True = ignored by that rule.

    behind_camera, valid3d (N,) bool; dims (N, 3) (W, H, L) m, NaN where missing; lidar_pts,
    segmentation_pts, depth_error (N,) float, -1 (or NaN) where unknown.
    """
    dims = np.asarray(dims, dtype=np.float64).reshape(-1, 3)
    return {
        "behind_camera": np.asarray(behind_camera, dtype=bool),
        "not_valid3D": ~np.asarray(valid3d, dtype=bool),
        # NaN compares False: missing dimensions are ignored too.
        "dimension<=0": ~np.all(dims > 0, axis=-1),
        # Counts of -1 mean "not measured"; only an explicit 0 says the object has no support.
        "lidar_pts==0": np.asarray(lidar_pts, dtype=np.float64) == 0,
        "segmentation_pts==0": np.asarray(segmentation_pts, dtype=np.float64) == 0,
        "depth_error>0.5": np.asarray(depth_error, dtype=np.float64) > 0.5,
    }


def training_filter_rules(center_z, box_height, image_height, truncation, visibility,
                          settings: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Named training-filter predicates over N annotations (Omni3D's loader settings); True = ignored.

    center_z (N,) m; box_height (N,) px of the 2D box the loader uses; image_height (N,) px;
    truncation, visibility (N,) in [0, 1], -1 = unknown (never filters).
    """
    s = {**OMNI3D_FILTER_SETTINGS, **(settings or {})}
    h = np.asarray(box_height, dtype=np.float64)
    trunc = np.asarray(truncation, dtype=np.float64)
    vis = np.asarray(visibility, dtype=np.float64)
    return {
        "max_depth": np.asarray(center_z, dtype=np.float64) > s["max_depth"],
        "min_height": (h <= s["min_height_thres"] * np.asarray(image_height, dtype=np.float64)) | (h <= 0),
        "truncation": (trunc >= 0) & (trunc >= s["truncation_thres"]),
        "visibility": (vis >= 0) & (vis <= s["visibility_thres"]),
    }


def omni3d_ignore_mask(behind_camera, valid3d, dims, lidar_pts, segmentation_pts, depth_error) -> np.ndarray:
    """Validity rules over N annotations -> (N,) bool (the evaluator's ground-truth ignore)."""
    rules = validity_rules(behind_camera, valid3d, dims, lidar_pts, segmentation_pts, depth_error)
    return np.logical_or.reduce(list(rules.values()))


def _unknown(box) -> bool:
    return box is None or all(v == -1 for v in box)


def loader_box_height(ann: dict[str, Any], settings: dict[str, Any] | None = None) -> float:
    """Height of the 2D box Omni3D's loader checks: tight (modal setting), else truncated, else projected."""
    s = {**OMNI3D_FILTER_SETTINGS, **(settings or {})}
    if s["modal_2D_boxes"] and not _unknown(ann.get("bbox2D_tight")):
        box = ann["bbox2D_tight"]
    elif s["trunc_2D_boxes"] and not _unknown(ann.get("bbox2D_trunc")):
        box = ann["bbox2D_trunc"]
    else:
        box = ann["bbox2D_proj"]
    return float(box[3] - box[1])


def omni3d_ignore_reasons(ann: dict[str, Any], image_height: float,
                          settings: dict[str, Any] | None = None) -> list[str]:
    """Why Omni3D's training loader would ignore this annotation (empty list: it is used)."""
    valid = validity_rules([bool(ann.get("behind_camera"))], [bool(ann.get("valid3D", False))],
                           [ann["dimensions"]], [ann.get("lidar_pts", -1)], [ann.get("segmentation_pts", -1)],
                           [ann.get("depth_error", -1)])
    why = [k for k in ("behind_camera", "not_valid3D") if valid[k][0]]
    if why:  # the loader stops at these two
        return why
    why = [k for k, v in valid.items() if v[0]]
    train = training_filter_rules([ann["center_cam"][2]], [loader_box_height(ann, settings)], [image_height],
                                  [ann.get("truncation", -1)], [ann.get("visibility", -1)], settings)
    return why + [k for k, v in train.items() if v[0]]


def omni3d_is_ignore(ann: dict[str, Any], image_height: float, settings: dict[str, Any] | None = None) -> bool:
    return bool(omni3d_ignore_reasons(ann, image_height, settings))
