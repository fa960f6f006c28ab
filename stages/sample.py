"""Table stage `sample`: the paper's three-phase balanced sampling of the val and test splits
(greedy cover, balanced fill, per-category patching; :mod:`datagen.sampling`)."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.sampling import SampleConfig, run_sample
from datagen.store import Workspace
from schemas import SplitRow
from schemas.sampling import SplitCategoryRow

register_section("sample", SampleConfig)


@register_stage
class SampleStage(TableStage):
    name = "sample"
    version = 2  # 2: annotations an annotation-level filter (depicted, composite) failed leave the pool
    inputs = ("selected", "objects", "final_candidates", "images", "annotations", "filter_results")
    outputs = (SplitRow, SplitCategoryRow)
    config_section = "sample"

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_sample(ws, config)
