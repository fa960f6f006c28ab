"""The Omni3D annotation format as its loaders read it, and their ignore rules.

One definition used by the exporter (every annotation exported as valid must pass these rules) and
by the evaluator. The rules are those of Omni3D's ``is_ignore`` (cubercnn/data/datasets.py) with its
default filter settings; ``-1`` means "unknown" and never triggers a rule that tests for ``0``.
"""

from __future__ import annotations

from typing import Any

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


def _unknown(box) -> bool:
    return box is None or all(v == -1 for v in box)


def omni3d_ignore_reasons(ann: dict[str, Any], image_height: float,
                          settings: dict[str, Any] | None = None) -> list[str]:
    """Why Omni3D's loader would ignore this annotation (empty list: it is used for training/eval)."""
    s = {**OMNI3D_FILTER_SETTINGS, **(settings or {})}
    why = []
    if ann.get("behind_camera"):
        why.append("behind_camera")
    if not bool(ann.get("valid3D", False)):
        why.append("not_valid3D")
    if why:
        return why
    dims = ann["dimensions"]
    if any(d <= 0 for d in dims):
        why.append("dimension<=0")
    if ann["center_cam"][2] > s["max_depth"]:
        why.append("max_depth")
    if ann.get("lidar_pts") == 0:
        why.append("lidar_pts==0")
    if ann.get("segmentation_pts") == 0:
        why.append("segmentation_pts==0")
    if ann.get("depth_error", -1) > 0.5:
        why.append("depth_error>0.5")
    if s["modal_2D_boxes"] and not _unknown(ann.get("bbox2D_tight")):
        box = ann["bbox2D_tight"]
    elif s["trunc_2D_boxes"] and not _unknown(ann.get("bbox2D_trunc")):
        box = ann["bbox2D_trunc"]
    else:
        box = ann["bbox2D_proj"]
    height = box[3] - box[1]
    if height <= s["min_height_thres"] * image_height or height <= 0:
        why.append("min_height")
    trunc = ann.get("truncation", -1)
    if trunc >= 0 and trunc >= s["truncation_thres"]:
        why.append("truncation")
    vis = ann.get("visibility", -1)
    if vis >= 0 and vis <= s["visibility_thres"]:
        why.append("visibility")
    return why


def omni3d_is_ignore(ann: dict[str, Any], image_height: float, settings: dict[str, Any] | None = None) -> bool:
    return bool(omni3d_ignore_reasons(ann, image_height, settings))
