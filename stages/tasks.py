"""Table stage `tasks_ingest`: the gold, screening and reassignment rules over the annotators' judgements
(:mod:`datagen.human.ingest`); accepted judgements become ``selections_human`` rows (method human), every
completed assignment a ``batch_reviews`` row. Its inputs are the tables the task builder and the web app
write, so a new judgement part makes it (and the selection, the sample and the export after it) stale.
Also holds the ``[tasks]`` config section (`datagen tasks build`, `tasks build-screening`)."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.human.build import TasksConfig
from datagen.human.ingest import run_tasks_ingest
from datagen.store import Workspace
from schemas.human import BatchReviewRow, HumanSelectionRow

register_section("tasks", TasksConfig)


@register_stage
class TasksIngestStage(TableStage):
    name = "tasks_ingest"
    version = 1
    inputs = ("tasks", "task_batches", "assignments", "judgements")
    outputs = (BatchReviewRow, HumanSelectionRow)
    config_section = "tasks"

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_tasks_ingest(ws, config)
