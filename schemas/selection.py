"""Which candidate each annotation exports: the `selections` table."""

from __future__ import annotations

import enum

from pydantic import Field

from schemas.base import Row


class SelectionMethod(enum.StrEnum):
    human = "human"
    vlm = "vlm"
    policy = "policy"


class Quality(enum.StrEnum):
    good_fit = "good_fit"
    acceptable = "acceptable"
    unacceptable_3d = "unacceptable_3d"
    unacceptable_2d = "unacceptable_2d"


class SelectionRow(Row):
    """The chosen candidate of one annotation. candidate_id null: none acceptable (ignore3D)."""

    table_name = "selections"
    primary_key = ("annotation_id", "method")

    annotation_id: str
    candidate_id: str | None
    method: SelectionMethod
    quality: Quality | None = Field(None, description="unacceptable_* means ignore3D")
    reasons: list[str] = Field(default_factory=list)


class SplitRow(Row):
    """An image's evaluation split (val / test), written by `datagen sample`. Images not listed are train."""

    table_name = "splits"
    primary_key = ("image_id",)
    partitioned = False

    image_id: str
    split: str = Field(description="val | test")
    phase: str = Field(description="cover | fill | patch: the sampling phase that picked it")
