"""Derive Arrow schemas from pydantic row models, so no schema is written twice.

Supported field types: str, int, float, bool, datetime, str-valued Enum (stored as string),
``X | None`` (nullable), ``list[X]`` (Arrow list), fixed-size vectors ``Annotated[list[X], Len(n, n)]``
(Arrow fixed_size_list — e.g. a 3-vector or, nested, a 3×3 matrix), nested pydantic models
(Arrow struct) and ``dict[str, X]`` (Arrow map).
"""

from __future__ import annotations

import datetime as dt
import enum
import types
import typing
from functools import cache

import annotated_types
import pyarrow as pa
from pydantic import BaseModel

SCHEMA_VERSION_KEY = b"datagen.schema_version"
TABLE_KEY = b"datagen.table"

_SCALARS: dict[type, pa.DataType] = {
    str: pa.string(),
    int: pa.int64(),
    float: pa.float64(),
    bool: pa.bool_(),
    dt.datetime: pa.timestamp("us", tz="UTC"),
    dt.date: pa.date32(),
    bytes: pa.binary(),
}


def _fixed_len(metadata: list) -> int | None:
    for m in metadata:
        if isinstance(m, annotated_types.Len) and m.max_length == m.min_length:
            return m.min_length
        if isinstance(m, annotated_types.MinLen | annotated_types.MaxLen):
            continue
    return None


def arrow_type(annotation: typing.Any, metadata: list | None = None) -> tuple[pa.DataType, bool]:
    """Arrow type of a Python/pydantic annotation -> (type, nullable)."""
    metadata = list(metadata or [])
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        base, *extra = typing.get_args(annotation)
        return arrow_type(base, metadata + list(extra))
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"only Optional[X] unions map to Arrow, got {annotation}")
        t, _ = arrow_type(args[0], metadata)
        return t, True
    if origin is list:
        (item,) = typing.get_args(annotation)
        item_type, _ = arrow_type(item)
        # Items are nullable in Arrow terms: a null list slot (an Optional vector) has null children,
        # which casts reject under a non-null item. pydantic validates the items themselves.
        field = pa.field("item", item_type, nullable=True)
        n = _fixed_len(metadata)
        return (pa.list_(field, n) if n is not None else pa.list_(field)), False
    if origin is dict:
        key, value = typing.get_args(annotation)
        kt, _ = arrow_type(key)
        vt, _ = arrow_type(value)
        return pa.map_(kt, vt), False
    if isinstance(annotation, type):
        if issubclass(annotation, BaseModel):
            # Children of a struct are nullable in Arrow terms: a null struct has null children, and
            # casts (e.g. from DuckDB results) reject non-null children under a null parent.
            return pa.struct([f.with_nullable(True) for f in arrow_schema(annotation)]), False
        if issubclass(annotation, enum.Enum):
            return pa.string(), False
        for py, at in _SCALARS.items():
            if issubclass(annotation, py) and not (py is int and annotation is bool):
                return at, False
    raise TypeError(f"no Arrow mapping for {annotation!r}")


@cache
def arrow_schema(model: type[BaseModel]) -> pa.Schema:
    """The Arrow schema of a pydantic model, fields in declaration order.

    A row model that declares ``table_name`` and ``schema_version`` class variables gets them in the
    schema metadata, so every Parquet part records the version it was written with.
    """
    fields = []
    for name, info in model.model_fields.items():
        t, nullable = arrow_type(info.annotation, info.metadata)
        fields.append(pa.field(name, t, nullable=nullable))
    meta = {}
    if getattr(model, "table_name", None):
        meta[TABLE_KEY] = str(model.table_name).encode()
        meta[SCHEMA_VERSION_KEY] = str(model.schema_version).encode()
    return pa.schema(fields, metadata=meta or None)


def _to_plain(v: typing.Any) -> typing.Any:
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, BaseModel):
        return {k: _to_plain(x) for k, x in v.__dict__.items()}
    if isinstance(v, list):
        return [_to_plain(x) for x in v]
    if isinstance(v, dict):
        return [(k, _to_plain(x)) for k, x in v.items()]
    return v


def rows_to_table(model: type[BaseModel], rows: typing.Iterable[BaseModel]) -> pa.Table:
    """Validated model instances -> Arrow table with the model's schema."""
    schema = arrow_schema(model)
    cols: dict[str, list] = {f.name: [] for f in schema}
    for r in rows:
        for name in cols:
            cols[name].append(_to_plain(getattr(r, name)))
    return pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in schema}, schema=schema)


def columns_to_table(model: type[BaseModel], columns: dict[str, typing.Any]) -> pa.Table:
    """Whole-table path: columns (lists or numpy arrays) -> Arrow table, checked by the schema.

    Used by stages that write millions of rows, where validating each row with pydantic is too slow:
    Arrow enforces types and nullability column by column instead.
    """
    schema = arrow_schema(model)
    missing = [f.name for f in schema if f.name not in columns]
    extra = [k for k in columns if k not in schema.names]
    if missing or extra:
        raise ValueError(f"{model.__name__}: missing columns {missing}, unexpected columns {extra}")
    arrays = []
    for f in schema:
        col = columns[f.name]
        arr = col if isinstance(col, pa.Array | pa.ChunkedArray) else pa.array(col, type=f.type)
        if arr.type != f.type:
            arr = arr.cast(f.type)
        if not f.nullable and arr.null_count:
            raise ValueError(f"{model.__name__}.{f.name}: {arr.null_count} null values in a non-null column")
        arrays.append(arr)
    return pa.Table.from_arrays(arrays, schema=schema)
