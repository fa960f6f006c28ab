"""Table stage `vlm_select`: the highest-scoring candidate per annotation when its total is greater than
``vlm_select.total_greater_than`` (table ``selections_vlm``; :mod:`datagen.vlm.selection`)."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.store import Workspace
from datagen.vlm.config import VlmSelectConfig
from datagen.vlm.selection import run_vlm_select
from schemas import SelectionVlmRow

register_section("vlm_select", VlmSelectConfig)


@register_stage
class VlmSelectStage(TableStage):
    name = "vlm_select"
    version = 1
    inputs = ("candidate_scores", "final_candidates", "filter_results", "selections_human")
    outputs = (SelectionVlmRow,)
    config_section = "vlm_select"
    reads_config = ("vlm_score", "vlm", "select")  # which scorer's scores; the tie ranking

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_vlm_select(ws, config)
