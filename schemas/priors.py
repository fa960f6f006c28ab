"""Rows of the ``size_priors`` table: the physical size range of each category's 3D box.

A prior gives, in metres, the range of each *sorted* box axis (shortest, middle, longest), whether
the category is flat (one negligible dimension: a rug, a book) or elongated (one dominant dimension:
a pole, a pen), the largest plausible ratio of a box's extent along camera Z to its extent along
camera X, and whether instances have a nearly fixed size or vary a lot. Priors come from three
origins; per category the effective one is ``user`` > ``llm`` > ``builtin``.
"""

from __future__ import annotations

import enum
from typing import Any

from pydantic import Field, model_validator

from schemas.base import Row

# Longest axis any prior may claim (a stadium, a ship): beyond it a value is a unit mistake.
MAX_AXIS_M = 1000.0
MAX_DEPTH_WIDTH_RATIO = 100.0
RANGE_FIELDS = ("shortest_min", "shortest_max", "middle_min", "middle_max", "longest_min", "longest_max")


class SizeClass(enum.StrEnum):
    fixed = "fixed"
    variable = "variable"


class PriorOrigin(enum.StrEnum):
    user = "user"
    llm = "llm"
    builtin = "builtin"


def size_range_problems(values: dict[str, Any]) -> list[str]:
    """What is inconsistent in six range fields (empty when they are fine).

    Each range must have min <= max, and the sorted axes must be ordered at both ends
    (shortest <= middle <= longest for the minima and for the maxima), since a sorted triple can
    never have a shortest axis longer than its middle one.
    """
    v = {k: float(values[k]) for k in RANGE_FIELDS}
    problems = []
    for axis in ("shortest", "middle", "longest"):
        if v[f"{axis}_min"] > v[f"{axis}_max"]:
            problems.append(f"{axis}_min {v[f'{axis}_min']} > {axis}_max {v[f'{axis}_max']}")
    for end in ("min", "max"):
        s, m, lo = v[f"shortest_{end}"], v[f"middle_{end}"], v[f"longest_{end}"]
        if not s <= m <= lo:
            problems.append(f"axes not ordered: shortest_{end} {s}, middle_{end} {m}, longest_{end} {lo}")
    return problems


class SizePriorRow(Row):
    """One category's 3D size prior from one origin (metres, sorted axes)."""

    table_name = "size_priors"
    primary_key = ("category_id", "origin")
    partitioned = False

    category_id: str = Field(description="vocabulary key (normalized category name)")
    name: str | None = Field(None, description="display name the prior was asked or written for")
    shortest_min: float = Field(gt=0, le=MAX_AXIS_M, description="shortest box axis, lower bound (m)")
    shortest_max: float = Field(gt=0, le=MAX_AXIS_M, description="shortest box axis, upper bound (m)")
    middle_min: float = Field(gt=0, le=MAX_AXIS_M, description="middle box axis, lower bound (m)")
    middle_max: float = Field(gt=0, le=MAX_AXIS_M, description="middle box axis, upper bound (m)")
    longest_min: float = Field(gt=0, le=MAX_AXIS_M, description="longest box axis, lower bound (m)")
    longest_max: float = Field(gt=0, le=MAX_AXIS_M, description="longest box axis, upper bound (m)")
    is_flat: bool = Field(description="one negligible dimension: the absolute check skips the shortest axis")
    is_elongated: bool = Field(description="one dominant dimension: the check skips the shortest and longest axes")
    max_depth_width_ratio: float = Field(
        gt=0, le=MAX_DEPTH_WIDTH_RATIO, description="largest plausible camera-Z / camera-X extent ratio"
    )
    size_class: SizeClass = Field(description="fixed (tolerance 1.5x) | variable (3x)")
    origin: PriorOrigin = Field(description="user | llm | builtin; per category user wins over llm over builtin")
    model: str | None = Field(None, description="LLM that estimated it (origin llm)")
    prompt_version: str | None = Field(None, description="priors.prompt_version of the request (origin llm)")
    raw_reply: str | None = Field(None, description="the LLM's reply, or the imported record as read")
    updated_at: str = Field(description="ISO-8601 UTC time the row was written")

    @model_validator(mode="after")
    def _ranges_consistent(self) -> SizePriorRow:
        problems = size_range_problems(self.__dict__)
        if problems:
            raise ValueError("; ".join(problems))
        return self
