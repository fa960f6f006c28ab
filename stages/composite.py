"""Table stage `composite`: the VLM's composite-image filter (with the optional CPU seam pre-check), one
annotation-level ``filter_results`` row per annotation of every image checked (:mod:`datagen.vlm.filters`);
skipped without a VLM."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.store import Workspace
from datagen.vlm.config import CompositeConfig
from datagen.vlm.filters import run_composite
from schemas import FilterResultRow, VlmReplyRow

register_section("composite", CompositeConfig)


@register_stage
class CompositeStage(TableStage):
    name = "composite"
    version = 1
    inputs = ("objects", "images")
    after = ("rules",)
    outputs = (FilterResultRow, VlmReplyRow)
    config_section = "composite"
    reads_config = ("vlm",)

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_composite(ws, config)
