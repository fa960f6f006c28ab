"""Refinement of one candidate row: translation (``translate``) and rotation (``rotate``).

translate: only the centre moves (5³ grid + L-BFGS-B, adaptive switch to height-based scaling;
:func:`datagen.lifting.translate.optimize_translation`). rotate: gravity alignment, then a yaw
refinement kept only when it lowers the loss (:func:`datagen.lifting.rotate.optimize_rotation`).
Both compare the box with the object's points and anchors (the artifact the candidates stage
wrote) and with its 2D box at the working resolution.

An *amodal* candidate (diagnostic ``amodal`` = 1: its generator completed the object beyond what
the camera sees, e.g. ``mesh_complete`` behind an occluder) keeps its centre and yaw: both losses
compare the box with the modal view (the 2D box of the visible part, the faces the points should
touch), which a completed box rightly exceeds, so moving it towards them undoes the completion; and
its box holds the object's points by construction. Its loss is still computed (without the 2D
term), for the selection's tie-break.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pyarrow as pa

from datagen.engine.contract import RowError
from datagen.geometry.camera import scale_boxes_xyxy
from datagen.lifting.context import load_object_points, outline_shape
from datagen.lifting.refine_config import RotateConfig, TranslateConfig
from datagen.lifting.rotate import optimize_rotation
from datagen.lifting.translate import optimize_translation
from datagen.store import Workspace
from schemas import RotatedCandidateRow, TranslatedCandidateRow

RefineTarget = tuple[dict, dict, np.ndarray, np.ndarray, np.ndarray]  # candidate, geometry, box2d, points, anchors


def refine_targets(ws: Workspace, inputs: dict[str, pa.Table], source_table: str) -> Iterator[tuple[str, RefineTarget]]:
    """(candidate_id, (candidate row, geometry row, 2D box (4,) at working px, points (N, 3), anchors (256, 3)))
    for every candidate of ``source_table`` whose object has points."""
    geometry = {r["image_id"]: r for r in inputs["geometry"].to_pylist()}
    images = {r["image_id"]: r for r in inputs["images"].to_pylist()}
    objects = {r["annotation_id"]: r for r in inputs["objects"].to_pylist()}
    points = load_object_points(ws, inputs["object_points"].to_pylist())
    for c in inputs[source_table].to_pylist():
        aid = c["annotation_id"]
        if aid not in points:
            continue
        img, geo = images[c["image_id"]], geometry[c["image_id"]]
        sx, sy = geo["working_width"] / img["width"], geo["working_height"] / img["height"]
        box2d = scale_boxes_xyxy(np.asarray(objects[aid]["bbox_xyxy"], dtype=np.float64), sx, sy)
        yield c["candidate_id"], (c, geo, box2d, *points[aid])


def _is_amodal(candidate: dict) -> bool:
    return dict(candidate.get("diagnostics") or {}).get("amodal", 0.0) >= 0.5


def _for_candidate(candidate: dict, cfg: TranslateConfig) -> TranslateConfig:
    """The translation settings a candidate is refined with: an amodal one is only scored (one grid
    point, no optimisation, no switch, no 2D term)."""
    if not _is_amodal(candidate):
        return cfg
    return cfg.model_copy(update={"w_2d": 0.0, "adaptive_switch": False, "percentile_scaling": False,
                                  "grid_steps": 1, "max_iter": 0})


def translate_candidate(target: RefineTarget, cfg: TranslateConfig) -> TranslatedCandidateRow:
    c, geo, box2d, points, anchors = target
    cfg = _for_candidate(c, cfg)
    K = np.asarray(geo["K_px"])
    res = optimize_translation(np.asarray(c["center_cam"]), np.asarray(c["dimensions"]), np.asarray(c["R_cam"]),
                               anchors, points, box2d, K, (geo["working_width"], geo["working_height"]), cfg,
                               outline_shape(c))
    if not np.all(np.isfinite(res.center)):
        raise RowError("translate_failed", f"{c['candidate_id']}: non-finite centre after optimisation")
    diag: dict[str, Any] = dict(c["diagnostics"] or {})
    diag.update({f"translate_{k}": float(v) for k, v in res.diagnostics.items() if np.isfinite(v)})
    diag["translate_loss_before"] = float(res.loss_before)
    return TranslatedCandidateRow(**{**c, "step": "translated", "center_cam": [float(x) for x in res.center],
                                     "loss": float(res.loss_after), "method": res.method,
                                     "iou2d": float(res.iou2d), "diagnostics": diag})


def rotate_candidate(target: RefineTarget, cfg: RotateConfig, tcfg: TranslateConfig) -> RotatedCandidateRow:
    c, geo, box2d, points, anchors = target
    if _is_amodal(c):
        cfg = cfg.model_copy(update={"yaw_refine": False, "retranslate": "none"})
    tcfg = _for_candidate(c, tcfg)
    K = np.asarray(geo["K_px"])
    res = optimize_rotation(np.asarray(c["center_cam"]), np.asarray(c["dimensions"]), np.asarray(c["R_cam"]),
                            anchors, points, box2d, K, np.asarray(geo["gravity_cam"]), cfg, tcfg,
                            (geo["working_width"], geo["working_height"]), outline_shape(c))
    diag: dict[str, Any] = dict(c["diagnostics"] or {})
    diag.update({"rotate_yaw_delta_deg": float(res.yaw_delta_deg), "rotate_improved": float(res.improved),
                 "rotate_loss_before": float(res.loss_before)})
    return RotatedCandidateRow(**{**c, "step": "rotated", "center_cam": [float(x) for x in res.center],
                                  "dimensions": [float(x) for x in res.dimensions],
                                  "R_cam": [[float(x) for x in r] for r in res.R],
                                  "loss": float(res.loss_after), "diagnostics": diag})
