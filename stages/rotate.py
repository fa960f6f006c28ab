"""Stage `rotate`: every translated candidate gravity-aligned, then its yaw refined when that lowers
the loss (:func:`datagen.lifting.refine.rotate_candidate`)."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import ShardStage, register_stage
from datagen.lifting.refine import refine_targets, rotate_candidate
from datagen.lifting.refine_config import RotateConfig
from schemas import RotatedCandidateRow

register_section("rotate", RotateConfig)


@register_stage
class RotateStage(ShardStage):
    name = "rotate"
    version = 3  # 2: cylinder outlines, no yaw search for round objects; 3: amodal candidates: 3D terms only
    inputs = ("images", "geometry", "objects", "object_points", "candidates_translated")
    outputs = (RotatedCandidateRow,)
    config_section = "rotate"

    def items(self, inputs, config):
        return refine_targets(self.ws, inputs, "candidates_translated")

    def process(self, item, config: Config):
        return [rotate_candidate(item, config["rotate"], config["translate"])]  # type: ignore[arg-type]
