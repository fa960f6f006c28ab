"""Table stage `select`: the policy selection of one candidate per annotation among those that passed
every filter (:mod:`datagen.selection`); human and VLM selections take precedence (view ``selected``)."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.selection import SelectConfig, run_select
from datagen.store import Workspace
from schemas import SelectionPolicyRow

register_section("select", SelectConfig)


@register_stage
class SelectStage(TableStage):
    name = "select"
    version = 2  # writes selections_policy (was the selections table)
    inputs = ("final_candidates", "filter_results", "objects")
    outputs = (SelectionPolicyRow,)
    config_section = "select"

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_select(ws, config)
