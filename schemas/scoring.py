"""Per-candidate scores of the six perceptual criteria: the `candidate_scores` table (stage `vlm_score`).

The paper's fine-tuned VLM scores a crop with the candidate's projected wireframe on category
correctness (0..1) and scale, translation, shape, rotation and vertical tilt (0..2 each); the total
(0..11) drives ``vlm_select`` (> 10) and ``small_upgrade`` (>= 10 with category 1).
"""

from __future__ import annotations

import enum

from pydantic import Field, model_validator

from schemas.base import Row


class ScorerName(enum.StrEnum):
    vlm = "vlm"
    geometric = "geometric"


CRITERIA = ("category", "scale", "translation", "shape", "rotation", "tilt")


class CandidateScoreRow(Row):
    """One scorer's six criteria for one candidate; ``total`` is their sum."""

    table_name = "candidate_scores"
    primary_key = ("candidate_id", "scorer")

    annotation_id: str
    candidate_id: str
    scorer: ScorerName
    model: str = Field(description="model name that produced the scores (the request's model for vlm)")
    prompt_version: str | None = Field(None, description="version of the prompt file (vlm); null for geometric")
    category: int = Field(ge=0, le=1, description="category correctness, 0..1")
    scale: int = Field(ge=0, le=2)
    translation: int = Field(ge=0, le=2)
    shape: int = Field(ge=0, le=2)
    rotation: int = Field(ge=0, le=2)
    tilt: int = Field(ge=0, le=2, description="vertical tilt alignment, 0..2")
    total: int = Field(ge=0, le=11, description="sum of the six criteria, 0..11")
    reply: str | None = Field(None, description="the scorer's raw reply (JSON text)")

    @model_validator(mode="after")
    def _total_is_the_sum(self) -> CandidateScoreRow:
        s = self.category + self.scale + self.translation + self.shape + self.rotation + self.tilt
        if self.total != s:
            raise ValueError(f"total {self.total} is not the sum of the six criteria ({s})")
        return self
