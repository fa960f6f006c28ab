"""Table stage `cap`: at most five surviving candidates per annotation, by ``select.generator_priority``
(:mod:`datagen.filters.cap`); it reads the other filters' results, so it runs after them, and the
selection and the annotators' tasks read its rows."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.filters.cap import CapConfig, run_cap
from datagen.store import Workspace
from schemas import FilterResultRow

register_section("cap", CapConfig)


@register_stage
class CapStage(TableStage):
    name = "cap"
    version = 1
    inputs = ("final_candidates", "filter_results")
    outputs = (FilterResultRow,)
    config_section = "cap"
    reads_config = ("select",)  # the ranking is the selection's

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_cap(ws, config)
