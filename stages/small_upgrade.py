"""Table stage `small_upgrade`: small objects re-admitted by their scores (table
``selections_small_upgrade``; :mod:`datagen.vlm.selection`)."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.store import Workspace
from datagen.vlm.config import SmallUpgradeConfig
from datagen.vlm.selection import run_small_upgrade
from schemas import SelectionSmallUpgradeRow

register_section("small_upgrade", SmallUpgradeConfig)


@register_stage
class SmallUpgradeStage(TableStage):
    name = "small_upgrade"
    version = 1
    inputs = ("candidate_scores", "final_candidates", "filter_results", "objects", "selections_human")
    outputs = (SelectionSmallUpgradeRow,)
    config_section = "small_upgrade"
    reads_config = ("vlm_score", "vlm", "select")

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_small_upgrade(ws, config)
