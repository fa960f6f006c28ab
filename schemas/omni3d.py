"""The Omni3D annotation format as its loaders read it, and their ignore rules.

One definition used by the exporter (every annotation exported as valid must pass these rules) and
by the evaluator. The rules are those of Omni3D's ``is_ignore`` (cubercnn/data/datasets.py) and of
WildDet3D's ``COCO3D.is_ignore`` (wilddet3d/data/datasets/coco3d.py, the same rules) with their
default filter settings; ``-1`` means "unknown" and never triggers a rule that tests for ``0``.

Two groups: *validity* rules (behind the camera, not valid3D, a dimension <= 0, no LiDAR / mask
support, depth error) and the loaders' *filter* rules (maximum depth, minimum and maximum 2D height,
truncation, visibility, ignored category names). WildDet3D's evaluation loads its ground truth
through the same loader, so both groups decide which GT counts there. Each rule is one vectorised
predicate; the mask is their OR and the reasons are their names.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from schemas.base import Corners8, Mat3, Vec3, Vec4
from schemas.core import Source
from schemas.selection import Quality

# Omni3D / Cube R-CNN defaults (DATASETS.* in cubercnn's config), which WildDet3D's COCO3D loader
# keeps (its max_depth default is 1e8 there too).
OMNI3D_FILTER_SETTINGS: dict[str, Any] = {
    "visibility_thres": 0.33333333,
    "truncation_thres": 0.33333333,
    "min_height_thres": 0.0625,
    "max_height_thres": 1.50,
    "max_depth": 1e8,
    "modal_2D_boxes": False,
    "trunc_2D_boxes": True,
    "ignore_names": ("dontcare", "ignore", "void"),
}

IMAGE_FIELDS = ("id", "dataset_id", "file_path", "width", "height", "K", "src_90_rotate", "src_flagged")
ANNOTATION_FIELDS = (
    "id", "image_id", "category_id", "category_name", "valid3D", "bbox2D_tight", "bbox2D_proj", "bbox2D_trunc",
    "bbox3D_cam", "center_cam", "dimensions", "R_cam", "behind_camera", "visibility", "truncation",
    "segmentation_pts", "lidar_pts", "depth_error",
)
DATAGEN_ANNOTATION_FIELDS = ("ignore3D", "ignore_reasons", "human_quality", "source_model", "selection_method",
                             "score_total", "datagen_id")
# What makes the file a COCO detection file too (pycocotools' COCOeval "bbox", FiftyOne, detectron2).
COCO_ANNOTATION_FIELDS = ("bbox", "area", "iscrowd")


# ------------------------------------------------------------------------- export records (Parquet schemas)
# One model per exported record; the Parquet export writes with their Arrow schemas (schemas.arrow),
# so a column's type never depends on the values of the first batch. Field order = the JSON's key order.
# The exporter builds plain dicts (millions of rows); the models are the schema, not a per-row validator.


class Omni3DImage(BaseModel):
    """One exported image: pixels of the original image, K (3 x 3) px for it."""

    model_config = ConfigDict(extra="forbid")

    id: int
    dataset_id: int = Field(description="the source's position in the Source enum; -1 unknown")
    dataset_name: str | None
    file_path: str
    width: int
    height: int
    K: Mat3
    src_90_rotate: int
    src_flagged: bool
    datagen_id: str
    gravity_cam: Vec3 | None = Field(None, description="(ours) unit down vector in the camera frame, the geometry "
                                     "stage's; read back by `ingest omni3d` and the `import` depth backend")


class Omni3DCategory(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: int
    name: str
    rare_category: bool = Field(description="too few val/test images: the evaluator skips it")


class Omni3DAnnotation(BaseModel):
    """One exported annotation. Camera frame metres, boxes XYXY px of the original image, -1 = unknown;
    ``bbox`` is XYWH px of the loader box (:func:`loader_boxes_xyxy`) and ``area`` its w * h px²."""

    model_config = ConfigDict(extra="forbid")

    id: int
    image_id: int
    category_id: int
    category_name: str
    bbox2D_tight: Vec4
    segmentation_pts: int = Field(description="mask area px; -1 without a mask")
    lidar_pts: int = Field(description="depth points on the object; -1 unknown")
    depth_error: float
    human_quality: Quality | None = Field(description="the annotator's rating, when a human selected the box")
    source_model: str | None = Field(description="generator of the exported box")
    selection_method: str | None = Field(description="how the box was chosen: human | vlm | geometric | policy "
                                         "(gt in a ground-truth export); null when no selection ran")
    score_total: int = Field(description="the scorer's total (0..11) of the exported box (vlm, else geometric); "
                             "-1 when not scored")
    datagen_id: str
    source: Source
    center_cam: Vec3
    dimensions: Vec3 = Field(description="(W, H, L) m")
    R_cam: Mat3
    bbox3D_cam: Corners8
    bbox2D_proj: Vec4
    bbox2D_trunc: Vec4
    behind_camera: bool
    truncation: float
    visibility: float
    valid3D: bool
    ignore3D: int
    ignore_reasons: list[str]
    bbox: Vec4 = Field(description="COCO XYWH px of the loader box")
    area: float = Field(description="w * h of bbox, px²")
    iscrowd: int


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
                          settings: dict[str, Any] | None = None, category_name=None) -> dict[str, np.ndarray]:
    """Named loader-filter predicates over N annotations (Omni3D's / WildDet3D's settings); True = ignored.

    center_z (N,) m; box_height (N,) px of the 2D box the loader uses (:func:`loader_boxes_xyxy`),
    NaN where no box is known (the height rules cannot fire); image_height (N,) px; truncation,
    visibility (N,) in [0, 1], -1 (or NaN) = unknown (never filters); category_name (N,) str or None
    (the name rule is skipped). Bounds as the loaders write them: ignored when z > max_depth,
    h <= min_height_thres * H, h >= max_height_thres * H, truncation >= truncation_thres,
    visibility <= visibility_thres, or the name is one of ignore_names.
    """
    s = {**OMNI3D_FILTER_SETTINGS, **(settings or {})}
    h = np.asarray(box_height, dtype=np.float64)
    image_h = np.asarray(image_height, dtype=np.float64)
    trunc = np.asarray(truncation, dtype=np.float64)
    vis = np.asarray(visibility, dtype=np.float64)
    rules = {
        "max_depth": np.asarray(center_z, dtype=np.float64) > s["max_depth"],
        "min_height": (h <= s["min_height_thres"] * image_h) | (h <= 0),
        "max_height": h >= s["max_height_thres"] * image_h,
        "truncation": (trunc >= 0) & (trunc >= s["truncation_thres"]),
        "visibility": (vis >= 0) & (vis <= s["visibility_thres"]),
    }
    if category_name is not None:
        ignore_names = set(s["ignore_names"])
        rules["ignore_name"] = np.fromiter((x in ignore_names for x in category_name), dtype=bool,
                                           count=len(category_name))
    return rules


def omni3d_ignore_mask(behind_camera, valid3d, dims, lidar_pts, segmentation_pts, depth_error) -> np.ndarray:
    """Validity rules over N annotations -> (N,) bool (the evaluator's ground-truth ignore)."""
    rules = validity_rules(behind_camera, valid3d, dims, lidar_pts, segmentation_pts, depth_error)
    return np.logical_or.reduce(list(rules.values()))


def _boxes(values, n: int) -> np.ndarray:
    """(n, 4) float64 from a list of n boxes (or an array), NaN rows where a box is missing or malformed."""
    try:
        return np.asarray(values, dtype=np.float64).reshape(n, 4)
    except (TypeError, ValueError):
        out = np.full((n, 4), np.nan)
        for i, v in enumerate(values):
            try:
                out[i] = np.asarray(v, dtype=np.float64).reshape(4)
            except (TypeError, ValueError):
                pass
        return out


def loader_boxes_xyxy(tight, proj, trunc, settings: dict[str, Any] | None = None) -> np.ndarray:
    """The 2D box Omni3D's and WildDet3D's loaders use, per annotation: (N, 4) XYXY px, NaN where none.

    tight, proj, trunc: ``bbox2D_tight``, ``bbox2D_proj``, ``bbox2D_trunc`` of N annotations, (N, 4)
    arrays or lists of 4-lists (None / NaN where the field is missing). The choice, in order: the
    tight box if ``modal_2D_boxes`` (off by default); the truncated box if ``trunc_2D_boxes`` (on) and
    it is known (not all four values -1); the projected box if known (x1 != -1); the tight box if
    known (x1 != -1). The loaders' own "known" tests, plus: a missing or non-finite box is unknown.
    The one definition of this choice: the evaluator's height rules and the exporter's COCO ``bbox``.
    """
    s = {**OMNI3D_FILTER_SETTINGS, **(settings or {})}
    n = len(tight)
    t, p, c = _boxes(tight, n), _boxes(proj, n), _boxes(trunc, n)
    finite = [np.all(np.isfinite(b), axis=1) for b in (t, p, c)]
    tight_ok, proj_ok = finite[0] & (t[:, 0] != -1), finite[1] & (p[:, 0] != -1)
    trunc_ok = finite[2] & ~np.all(c == -1, axis=1)
    out = np.full((n, 4), np.nan)
    todo = np.ones(n, dtype=bool)
    order = [(tight_ok & bool(s["modal_2D_boxes"]), t), (trunc_ok & bool(s["trunc_2D_boxes"]), c),
             (proj_ok, p), (tight_ok, t)]
    for ok, box in order:
        take = todo & ok
        out[take] = box[take]
        todo &= ~take
    return out


def loader_box_height(ann: dict[str, Any], settings: dict[str, Any] | None = None) -> float:
    """Height in px of the 2D box the loaders check (:func:`loader_boxes_xyxy`); NaN when none is known."""
    box = loader_boxes_xyxy([ann.get("bbox2D_tight")], [ann.get("bbox2D_proj")], [ann.get("bbox2D_trunc")],
                            settings)[0]
    return float(box[3] - box[1])


def omni3d_ignore_reasons_many(anns: list[dict[str, Any]], image_heights,
                               settings: dict[str, Any] | None = None) -> list[list[str]]:
    """Why Omni3D's / WildDet3D's loader would ignore each of N annotation dicts (an empty list: it is
    used), all rules evaluated over the N at once. image_heights (N,) px.

    Like the loaders' ``is_ignore``, an annotation behind the camera or not valid3D gets only those
    reasons (the loaders stop there); missing counts, errors, truncation and visibility are -1
    (unknown); ``dimensions`` and ``center_cam`` are required.
    """
    n = len(anns)
    if n == 0:
        return []

    def col(key: str, default: float) -> np.ndarray:
        return np.array([a.get(key, default) for a in anns], dtype=np.float64).reshape(n)

    return omni3d_ignore_reasons_arrays(
        np.array([bool(a.get("behind_camera")) for a in anns], dtype=bool),
        np.array([bool(a.get("valid3D", False)) for a in anns], dtype=bool),
        np.array([a["dimensions"] for a in anns], dtype=np.float64).reshape(n, 3),
        col("lidar_pts", -1), col("segmentation_pts", -1), col("depth_error", -1),
        [a.get("bbox2D_tight") for a in anns], [a.get("bbox2D_proj") for a in anns],
        [a.get("bbox2D_trunc") for a in anns], [a["center_cam"][2] for a in anns], image_heights,
        col("truncation", -1), col("visibility", -1), [a.get("category_name") for a in anns], settings)


def omni3d_ignore_reasons_arrays(behind_camera, valid3d, dims, lidar_pts, segmentation_pts, depth_error,
                                 tight, proj, trunc, center_z, image_heights, truncation, visibility,
                                 category_name, settings: dict[str, Any] | None = None) -> list[list[str]]:
    """:func:`omni3d_ignore_reasons_many` over columns of N annotations (the exporter's form).

    behind_camera, valid3d (N,) bool; dims (N, 3) m; lidar_pts, segmentation_pts, depth_error,
    truncation, visibility (N,), -1 = unknown; tight, proj, trunc (N, 4) XYXY px (NaN / None rows
    where missing); center_z (N,) m; image_heights (N,) px; category_name (N,) str or None."""
    n = len(center_z)
    if n == 0:
        return []
    valid = validity_rules(behind_camera, valid3d, dims, lidar_pts, segmentation_pts, depth_error)
    box = loader_boxes_xyxy(tight, proj, trunc, settings)
    train = training_filter_rules(center_z, box[:, 3] - box[:, 1], image_heights, truncation, visibility,
                                  settings, category_name)
    names = [*valid, *train]
    hits = np.stack([*valid.values(), *train.values()], axis=1)  # (N, rules)
    first = ("behind_camera", "not_valid3D")
    rest = [j for j, k in enumerate(names) if k not in first]
    hits[np.ix_(valid[first[0]] | valid[first[1]], rest)] = False  # the loaders stop at these two
    out: list[list[str]] = [[] for _ in range(n)]
    rows = np.flatnonzero(hits.any(axis=1))
    if len(rows):  # name each distinct combination of rules once
        patterns, which = np.unique(hits[rows], axis=0, return_inverse=True)
        named = [[names[j] for j in np.flatnonzero(pat).tolist()] for pat in patterns]
        for i, k in zip(rows.tolist(), which.reshape(-1).tolist(), strict=True):
            out[i] = list(named[k])
    return out


def omni3d_ignore_reasons(ann: dict[str, Any], image_height: float,
                          settings: dict[str, Any] | None = None) -> list[str]:
    """Why Omni3D's / WildDet3D's loader would ignore this annotation (empty list: it is used)."""
    return omni3d_ignore_reasons_many([ann], [image_height], settings)[0]


def omni3d_is_ignore(ann: dict[str, Any], image_height: float, settings: dict[str, Any] | None = None) -> bool:
    return bool(omni3d_ignore_reasons(ann, image_height, settings))
