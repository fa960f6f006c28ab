"""Per-split category statistics of the balanced val/test sampling: the `split_categories` table."""

from __future__ import annotations

from pydantic import Field

from schemas.base import Row


class SplitCategoryRow(Row):
    """One category in one evaluation split, counted over the split's pool annotations (selected boxes)."""

    table_name = "split_categories"
    primary_key = ("split", "category_id")
    partitioned = False

    split: str = Field(description="val | test")
    category_id: str
    n_images: int = Field(description="sampled images holding at least one pool annotation of the category")
    n_annotations: int = Field(description="pool annotations of the category in the split")
    rare_category: bool = Field(
        description="fewer than sample.min_per_category images: kept in the split, excluded from evaluation"
    )
