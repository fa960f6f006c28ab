"""Stage `translate`: every raw candidate's centre refined against the depth and the 2D box
(5³ grid + L-BFGS-B; :func:`datagen.lifting.refine.translate_candidate`)."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import ShardStage, register_stage
from datagen.lifting.refine import refine_targets, translate_candidate
from datagen.lifting.refine_config import TranslateConfig
from schemas import TranslatedCandidateRow

register_section("translate", TranslateConfig)


@register_stage
class TranslateStage(ShardStage):
    name = "translate"
    version = 3  # 2: faces-to-cloud tightness, min_improvement, cylinder outlines; 3: amodal candidates: 3D terms only
    inputs = ("images", "geometry", "objects", "object_points", "candidates_raw")
    outputs = (TranslatedCandidateRow,)
    config_section = "translate"

    def items(self, inputs, config):
        return refine_targets(self.ws, inputs, "candidates_raw")

    def process(self, item, config: Config):
        return [translate_candidate(item, config["translate"])]  # type: ignore[arg-type]
