"""Scorer backend ``scorer.geometric``: the six criteria from what the pipeline measured, no VLM.

The model (:mod:`datagen.scoring.model`) predicts scale, translation, shape, rotation and tilt
(0..2 each) from each candidate's features (:mod:`datagen.scoring.features`: 2D fit of the projected
box, the translate step's losses, inlier share and depth gaps against the object's points, size
against the category prior and the points, footprint coverage, yaw agreement with the points, the
box's tilt against gravity). ``category`` cannot be judged from geometry: it is 1 unless the
category's size prior rules the box out entirely (its ``size_absolute`` deviation factor above the
model's ``category_size_factor``, 5 by default), then 0. Total = the sum, 0..11.

Settings ``[vlm_score.geometric]``: ``model``, a model file written by ``datagen scorer fit``
(relative paths are under the workspace); empty = the shipped default, fitted on synthetic scenes.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import ConfigDict, Field

from datagen.config import Section
from datagen.models.base import BackendState, BackendStatus, Scorer, resolve_local_path

CATEGORY_NOTE = "category is 1 unless the size prior rules the box out entirely (geometry cannot see the category)"


class GeometricScorerSettings(Section):
    """The geometric scorer's model file."""

    model_config = ConfigDict(extra="forbid")

    model: str = Field("", description="model file from `datagen scorer fit` (relative: under the workspace); "
                       "empty = the shipped default (fitted on synth --preset eval scenes)")


class GeometricScorer(Scorer):
    name = "geometric"
    description = ("six criteria from the pipeline's measurements (no VLM): a calibrated model per criterion; "
                   "category is 1 unless the size prior rules the box out entirely")
    config_model: ClassVar[type[Section]] = GeometricScorerSettings

    @classmethod
    def status(cls, settings=None, root=None) -> BackendStatus:
        from datagen.scoring.model import DEFAULT_MODEL_PATH

        settings = settings if settings is not None else cls.config_model()
        path = resolve_local_path(settings.model, root) if settings.model else DEFAULT_MODEL_PATH
        if not path.exists():
            return BackendStatus(BackendState.needs_checkpoint, f"{cls.section_key()}.model = {path}")
        return BackendStatus(BackendState.ready, CATEGORY_NOTE)

    def setup(self, config=None) -> None:
        from datagen.scoring.model import GeometricModel

        self.require_ready()
        self._model = GeometricModel.load(self.local_path("model") if self.settings.model else None)

    @property
    def model(self):
        if getattr(self, "_model", None) is None:
            self.setup()
        return self._model

    def score(self, batch: list[dict[str, Any]]) -> list[dict[str, Any] | None]:
        """Per candidate (dicts with ``candidate_id``, final candidates of this backend's workspace), the
        ``candidate_scores`` fields: the six sub-scores, total, model and reply; in the batch's order.
        A candidate that is not a final candidate with a geometry row gets None and an ``errors`` row
        in ``self.bad`` (kind ``not_scorable``)."""
        from datagen.scoring.score import score_candidates
        from schemas import ErrorRow

        if self.ws is None:
            raise RuntimeError("scorer backend 'geometric' reads the candidates' measurements from a workspace: "
                               "construct it with ws=")
        if not hasattr(self, "bad"):
            self.bad: list[ErrorRow] = []
        ids = [str(r["candidate_id"]) for r in batch]
        got = {r["candidate_id"]: r for r in score_candidates(self.ws, ids, self.model)}
        for c in ids:
            if c not in got:
                self.bad.append(ErrorRow(stage="vlm_score", key=c, kind="not_scorable",
                                         message=f"{self.ws.root}: candidate {c} is not a final candidate with a "
                                         "geometry row; the geometric scorer has no measurements of it"))
        return [got.get(c) for c in ids]
