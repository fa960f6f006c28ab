"""Which candidate each annotation exports: the per-stage selection tables behind the `selections` view.

Each selecting stage writes its own table (one row model each, same columns): ``selections_policy``
(stage ``select``), ``selections_vlm`` (stage ``vlm_select``), ``selections_small_upgrade`` (stage
``small_upgrade``) and ``selections_human`` (stage ``tasks ingest``; plus who judged it). The view
``selections`` (:mod:`datagen.views`) is their ``UNION ALL BY NAME``; ``selected`` picks one per
annotation (human > vlm > geometric > policy).
"""

from __future__ import annotations

import enum

from pydantic import Field

from schemas.base import Row


class SelectionMethod(enum.StrEnum):
    human = "human"
    vlm = "vlm"
    geometric = "geometric"  # the scorer.geometric backend's scores, selected by vlm_select
    policy = "policy"


class Quality(enum.StrEnum):
    good_fit = "good_fit"
    acceptable = "acceptable"
    unacceptable_3d = "unacceptable_3d"
    unacceptable_2d = "unacceptable_2d"


class SelectionRow(Row):
    """The chosen candidate of one annotation. candidate_id null: none acceptable (ignore3D).

    The columns every selection table shares; not a table itself (the subclasses below are)."""

    primary_key = ("annotation_id", "method")

    annotation_id: str
    candidate_id: str | None
    method: SelectionMethod
    quality: Quality | None = Field(None, description="unacceptable_* means ignore3D")
    reasons: list[str] = Field(default_factory=list)


class SelectionPolicyRow(SelectionRow):
    """Stage ``select``: the generator-priority policy (method ``policy``)."""

    table_name = "selections_policy"


class SelectionVlmRow(SelectionRow):
    """Stage ``vlm_select``: the highest-scoring candidate above the threshold (method = the scorer,
    ``vlm`` or ``geometric``), or candidate_id null with reason ``vlm_below_threshold``."""

    table_name = "selections_vlm"


class SelectionSmallUpgradeRow(SelectionRow):
    """Stage ``small_upgrade``: a small object re-admitted by its scores (reason ``small_upgrade``)."""

    table_name = "selections_small_upgrade"


class SelectionHumanRow(SelectionRow):
    """Stage ``tasks ingest``: the annotators' choice (method ``human``) and who made it."""

    table_name = "selections_human"

    annotator_id: str | None = None
    batch_id: str | None = None
    task_id: str | None = None
    judgement_id: str | None = None


class SplitRow(Row):
    """An image's evaluation split (val / test), written by `datagen sample`. Images not listed are train."""

    table_name = "splits"
    primary_key = ("image_id",)
    partitioned = False

    image_id: str
    split: str = Field(description="val | test")
    phase: str = Field(description="cover | fill | patch: the sampling phase that picked it")
