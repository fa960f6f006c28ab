"""Schemas (pydantic -> Arrow), workspace store (atomic parts, versions), config and `datagen sql`."""

from __future__ import annotations

import enum
import json
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from pydantic import BaseModel

from datagen.config import ConfigError, parse_overrides
from datagen.store import SchemaVersionError, Workspace
from schemas import ErrorRow, Row, arrow_schema, columns_to_table, rows_to_table
from schemas.base import Mat3, Vec3

REPO = Path(__file__).resolve().parents[1]


class Color(enum.StrEnum):
    red = "red"
    blue = "blue"


class Inner(BaseModel):
    v: Vec3
    tag: str | None = None


class Sample(BaseModel):
    name: str
    color: Color
    count: int | None
    vec: Vec3
    mat: Mat3
    tags: list[str]
    inner: Inner | None
    scores: dict[str, float]


def test_arrow_schema_maps_every_kind_of_field():
    s = arrow_schema(Sample)
    assert s.field("name").type == pa.string() and not s.field("name").nullable
    assert s.field("color").type == pa.string()
    assert s.field("count").type == pa.int64() and s.field("count").nullable
    assert isinstance(s.field("vec").type, pa.FixedSizeListType) and s.field("vec").type.list_size == 3
    mat = s.field("mat").type
    assert mat.list_size == 3 and mat.value_type.list_size == 3
    assert s.field("tags").type == pa.list_(pa.string()) and not s.field("tags").nullable
    assert pa.types.is_struct(s.field("inner").type) and s.field("inner").nullable
    assert pa.types.is_map(s.field("scores").type)


def test_rows_round_trip_through_arrow():
    rows = [Sample(name="a", color="red", count=None, vec=[1, 2, 3], mat=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                   tags=["x"], inner=Inner(v=[0, 0, 1]), scores={"q": 0.5}),
            Sample(name="b", color=Color.blue, count=2, vec=[0, 0, 0], mat=[[0] * 3] * 3, tags=[], inner=None,
                   scores={})]
    t = rows_to_table(Sample, rows)
    back = t.to_pylist()
    assert back[0]["color"] == "red" and back[0]["inner"]["v"] == [0, 0, 1] and back[0]["scores"] == [("q", 0.5)]
    assert back[1]["inner"] is None and back[1]["count"] == 2


def test_columns_path_rejects_nulls_and_missing_columns():
    with pytest.raises(ValueError, match="null values in a non-null column"):
        columns_to_table(ErrorRow, {"stage": ["s"], "key": [None], "kind": ["k"], "message": ["m"], "file": [None],
                                    "shard": [None]})
    with pytest.raises(ValueError, match="missing columns"):
        columns_to_table(ErrorRow, {"stage": ["s"]})


def test_vector_length_is_validated():
    with pytest.raises(ValueError):
        Inner(v=[1, 2])


def test_init_writes_commented_config_and_catalog(tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    text = (ws.root / "datagen.toml").read_text()
    assert "[workspace]" in text and "[geometry]" in text
    # every key has a comment
    keys = [ln for ln in text.splitlines() if "=" in ln and not ln.startswith("#")]
    assert keys and all("#" in ln for ln in keys)
    assert (ws.root / "catalog.duckdb").exists() and (ws.root / "tables" / "images").is_dir()
    assert (ws.root / "artifacts").is_dir()


def test_set_overrides_and_errors(tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    cfg = ws.config(["geometry.gravity_iterations=12", "workspace.seed=7"])
    assert cfg["geometry"].gravity_iterations == 12 and cfg.workspace.seed == 7
    with pytest.raises(ConfigError, match="unknown key 'nope' in \\[geometry\\]"):
        ws.config(["geometry.nope=1"])
    with pytest.raises(ConfigError, match="unknown section"):
        parse_overrides(["nosuch.key=1"])
    with pytest.raises(ConfigError, match="^--set workspace.shard_size=0: workspace.shard_size: Input should be "
                                          "greater than 0 \\(given 0\\)$"):
        ws.config(["workspace.shard_size=0"])


def test_write_is_atomic_when_the_writer_dies(tmp_path, monkeypatch):
    ws = Workspace.init(tmp_path / "ws")
    table = rows_to_table(ErrorRow, [ErrorRow(stage="s", key="k", kind="x", message="m")])

    def boom(data, path, **kw):
        Path(path).write_bytes(b"PAR1 partial")  # a half-written file in the temp folder
        raise OSError("disk full")

    monkeypatch.setattr(pq, "write_table", boom)
    with pytest.raises(OSError):
        ws.write_part("errors", "s-000001.parquet", table)
    monkeypatch.undo()
    assert ws.parts("errors") == []
    assert ws.query("SELECT count(*) AS n FROM errors").to_pylist() == [{"n": 0}]


def test_incompatible_schema_version_is_a_clear_error(tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    t = rows_to_table(ErrorRow, [ErrorRow(stage="s", key="k", kind="x", message="m")])
    t = t.replace_schema_metadata({b"datagen.schema_version": b"99", b"datagen.table": b"errors"})
    pq.write_table(t, ws.table_dir("errors") / "old-000001.parquet")
    with pytest.raises(SchemaVersionError, match="old-000001.parquet.*schema version 99.*reads version 1"):
        ws.read("errors")


def test_sql_command_prints_json_rows(tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    ws.write_part("errors", "s-000001.parquet",
                  rows_to_table(ErrorRow, [ErrorRow(stage="s", key="k1", kind="x", message="m")]))
    p = subprocess.run([sys.executable, "-m", "datagen.cli", "sql", "-w", str(ws.root),
                        "SELECT key, kind FROM errors", "--json"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout) == [{"key": "k1", "kind": "x"}]
    # the persistent catalog has the same views for plain duckdb users
    import duckdb

    con = duckdb.connect(str(ws.root / "catalog.duckdb"), read_only=True)
    assert con.execute("SELECT count(*) FROM errors").fetchone()[0] == 1


def test_row_registry_knows_core_tables():
    from schemas import TABLES

    for t in ("images", "annotations", "errors", "stage_runs", "geometry", "filter_results"):
        assert t in TABLES
    assert issubclass(TABLES["images"], Row)
