"""Table stage `vlm_score`: six-criteria scores of each candidate surviving ``cap`` (table
``candidate_scores``; :mod:`datagen.vlm.scoring`); skipped when no scorer is available."""

from __future__ import annotations

from datagen.config import Config, register_section
from datagen.engine.contract import TableOutcome, TableStage, register_stage
from datagen.models.registry import with_backend_sections
from datagen.store import Workspace
from datagen.vlm.config import VlmScoreConfig
from datagen.vlm.scoring import run_vlm_score
from schemas import CandidateScoreRow

# [vlm_score.geometric] (the geometric scorer's model file) is a sub-section, like the other stages' backends.
register_section("vlm_score", with_backend_sections(VlmScoreConfig, "vlm_score"))


@register_stage
class VlmScoreStage(TableStage):
    name = "vlm_score"
    version = 1
    inputs = ("final_candidates", "filter_results", "objects", "images", "geometry")
    outputs = (CandidateScoreRow,)
    config_section = "vlm_score"
    reads_config = ("vlm", "select", "cap")  # the endpoint; the small objects' ranking and cap

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        return run_vlm_score(ws, config)
