"""Base class of every table row and the registry of tables.

A row model names its table, its schema version (bumped on any incompatible change) and its key.
``partitioned`` tables are written one Parquet part per shard by the stage engine; the others
(ingest tables) are written in large parts sorted by shard.
"""

from __future__ import annotations

from typing import Annotated, ClassVar

from annotated_types import Len
from pydantic import BaseModel, ConfigDict

Vec2 = Annotated[list[float], Len(2, 2)]
Vec3 = Annotated[list[float], Len(3, 3)]
Vec4 = Annotated[list[float], Len(4, 4)]
Mat3 = Annotated[list[Vec3], Len(3, 3)]
Corners8 = Annotated[list[Vec3], Len(8, 8)]

TABLES: dict[str, type[Row]] = {}


class Row(BaseModel):
    """One row of a table. Subclasses set ``table_name`` and register themselves."""

    model_config = ConfigDict(extra="forbid", use_enum_values=True)

    table_name: ClassVar[str] = ""
    schema_version: ClassVar[int] = 1
    primary_key: ClassVar[tuple[str, ...]] = ()
    partitioned: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("table_name")
        if name:
            TABLES[name] = cls


def table_model(name: str) -> type[Row]:
    try:
        return TABLES[name]
    except KeyError:
        raise KeyError(f"unknown table {name!r}; known tables: {sorted(TABLES)}") from None
