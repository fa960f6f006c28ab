"""Table stage `depicted`: the VLM's depicted-object filter, one annotation-level ``filter_results`` row per
annotation (:mod:`datagen.vlm.filters`); skipped without a VLM."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.store import Workspace
from datagen.vlm.config import DepictedConfig
from datagen.vlm.filters import run_depicted
from schemas import FilterResultRow, VlmReplyRow

register_section("depicted", DepictedConfig)


@register_stage
class DepictedStage(TableStage):
    name = "depicted"
    version = 1
    inputs = ("objects", "images")
    after = ("rules",)  # the paper's order; it reads no table rules writes
    outputs = (FilterResultRow, VlmReplyRow)
    config_section = "depicted"
    reads_config = ("vlm",)

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_depicted(ws, config)
