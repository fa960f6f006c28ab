"""Stages `translate` and `rotate`: refine every raw candidate against the depth and the 2D box.

translate: only the centre moves (5³ grid + L-BFGS-B, adaptive switch to height-based scaling);
rotate: gravity alignment, then a yaw refinement kept only when it lowers the loss.
Both read the object's points and anchors from the artifact the candidates stage wrote.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datagen.config import Config, register_section
from datagen.engine import RowError, ShardStage, register_stage
from datagen.geometry.camera import scale_boxes_xyxy
from datagen.lifting.refine_config import RotateConfig, TranslateConfig
from datagen.lifting.rotate import optimize_rotation
from datagen.lifting.translate import optimize_translation
from schemas import RotatedCandidateRow, TranslatedCandidateRow
from stages.candidates import load_object_points

register_section("translate", TranslateConfig)
register_section("rotate", RotateConfig)


def outline_shape(candidate: dict) -> str:
    """"cylinder" for a candidate its generator fitted as round (diagnostic ``round`` = 1), else "cuboid"."""
    return "cylinder" if dict(candidate.get("diagnostics") or {}).get("round", 0.0) >= 0.5 else "cuboid"


class _RefineStage(ShardStage):
    source_table: str = ""

    def items(self, inputs, config):
        geometry = {r["image_id"]: r for r in inputs["geometry"].to_pylist()}
        images = {r["image_id"]: r for r in inputs["images"].to_pylist()}
        objects = {r["annotation_id"]: r for r in inputs["objects"].to_pylist()}
        points = load_object_points(self.ws, inputs["object_points"].to_pylist())
        for c in inputs[self.source_table].to_pylist():
            aid = c["annotation_id"]
            if aid not in points:
                continue
            img, geo = images[c["image_id"]], geometry[c["image_id"]]
            sx, sy = geo["working_width"] / img["width"], geo["working_height"] / img["height"]
            box2d = scale_boxes_xyxy(np.asarray(objects[aid]["bbox_xyxy"], dtype=np.float64), sx, sy)
            yield c["candidate_id"], (c, geo, box2d, *points[aid])


@register_stage
class TranslateStage(_RefineStage):
    name = "translate"
    version = 2  # 2: faces-to-cloud tightness, min_improvement, cylinder outlines
    after = ("candidates",)
    inputs = ("images", "geometry", "objects", "object_points", "candidates_raw")
    outputs = (TranslatedCandidateRow,)
    config_section = "translate"
    source_table = "candidates_raw"

    def process(self, item: tuple[Any, ...], config: Config):
        c, geo, box2d, points, anchors = item
        cfg: TranslateConfig = config["translate"]  # type: ignore[assignment]
        K = np.asarray(geo["K_px"])
        res = optimize_translation(np.asarray(c["center_cam"]), np.asarray(c["dimensions"]), np.asarray(c["R_cam"]),
                                   anchors, points, box2d, K, (geo["working_width"], geo["working_height"]), cfg,
                                   outline_shape(c))
        if not np.all(np.isfinite(res.center)):
            raise RowError("translate_failed", f"{c['candidate_id']}: non-finite centre after optimisation")
        diag = dict(c["diagnostics"] or {})
        diag.update({f"translate_{k}": float(v) for k, v in res.diagnostics.items() if np.isfinite(v)})
        diag["translate_loss_before"] = float(res.loss_before)
        return [TranslatedCandidateRow(**{**c, "step": "translated", "center_cam": [float(x) for x in res.center],
                                          "loss": float(res.loss_after), "method": res.method,
                                          "iou2d": float(res.iou2d), "diagnostics": diag})]


@register_stage
class RotateStage(_RefineStage):
    name = "rotate"
    version = 2  # 2: cylinder outlines, no yaw search for round objects
    after = ("translate",)
    inputs = ("images", "geometry", "objects", "object_points", "candidates_translated")
    outputs = (RotatedCandidateRow,)
    config_section = "rotate"
    source_table = "candidates_translated"

    def process(self, item: tuple[Any, ...], config: Config):
        c, geo, box2d, points, anchors = item
        cfg: RotateConfig = config["rotate"]  # type: ignore[assignment]
        tcfg: TranslateConfig = config["translate"]  # type: ignore[assignment]
        K = np.asarray(geo["K_px"])
        res = optimize_rotation(np.asarray(c["center_cam"]), np.asarray(c["dimensions"]), np.asarray(c["R_cam"]),
                                anchors, points, box2d, K, np.asarray(geo["gravity_cam"]), cfg, tcfg,
                                (geo["working_width"], geo["working_height"]), outline_shape(c))
        diag = dict(c["diagnostics"] or {})
        diag.update({"rotate_yaw_delta_deg": float(res.yaw_delta_deg), "rotate_improved": float(res.improved),
                     "rotate_loss_before": float(res.loss_before)})
        return [RotatedCandidateRow(**{**c, "step": "rotated", "center_cam": [float(x) for x in res.center],
                                       "dimensions": [float(x) for x in res.dimensions],
                                       "R_cam": [[float(x) for x in r] for r in res.R],
                                       "loss": float(res.loss_after), "diagnostics": diag})]
