"""`datagen sql` only reads (issue 12.1): every writing statement is refused with exit 2 and leaves the
workspace as it was; reads over tables, views and Parquet files under the workspace still work, files
outside it do not."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from datagen.cli import app
from datagen.outcome import EXIT_OK, EXIT_USAGE
from datagen.sql_readonly import RefusedStatement, check_read_only, read_only_query
from tests.workspace_fixtures import make_toy_workspace


def cli(*args) -> tuple[int, str, str]:
    r = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.stdout, r.stderr


def snapshot(root: Path) -> dict[str, str]:
    """Every file of the workspace outside tmp/ with the hash of its bytes."""
    return {str(p.relative_to(root)): hashlib.blake2b(p.read_bytes(), digest_size=8).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.relative_to(root).parts[0] != "tmp"}


@pytest.fixture
def ws(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=4, shard_size=2)
    ws.refresh_catalog()
    return ws


def bad_statements(ws, outside: Path) -> list[str]:
    tables, cat = ws.tables_dir, ws.catalog_path
    return [
        f"COPY (SELECT * FROM annotations) TO '{tables}/annotations/ingest-x-0.parquet' (FORMAT parquet)",
        f"COPY annotations TO '{outside}/leak.csv'",
        f"EXPORT DATABASE '{outside}/export'",
        f"IMPORT DATABASE '{outside}/export'",
        f"ATTACH '{cat}' AS cat",
        f"ATTACH '{cat}' AS cat; DROP VIEW cat.annotations",
        "DETACH memory",
        "INSTALL httpfs",
        "FORCE INSTALL httpfs",
        "LOAD httpfs",
        "CREATE TABLE t AS SELECT 1 AS a",
        "CREATE OR REPLACE TEMP VIEW annotations AS SELECT 1 AS a",
        "DROP VIEW annotations",
        "ALTER VIEW annotations RENAME TO x",
        "INSERT INTO annotations SELECT * FROM annotations",
        "UPDATE annotations SET area = 0",
        "DELETE FROM annotations",
        "SET enable_external_access = true",
        "RESET lock_configuration",
        "PRAGMA enable_profiling",
        f"PRAGMA profiling_output = '{outside}/profile.json'",
        f"PRAGMA import_database('{outside}/export')",
        "CALL pragma_version()",
        "CHECKPOINT",
        "PREPARE p AS SELECT 1",
        "BEGIN TRANSACTION",
        "UPDATE EXTENSIONS",
        f"EXPLAIN ANALYZE COPY annotations TO '{outside}/x.csv'",
        f"SELECT count(*) FROM annotations; COPY annotations TO '{tables}/images/ingest-y-0.parquet'",
        f"/* a comment first */ COPY annotations TO '{outside}/c.csv'",
    ]


def test_every_writing_statement_is_refused_and_changes_nothing(ws, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    before = snapshot(ws.root)
    for stmt in bad_statements(ws, outside):
        code, out, err = cli("sql", "-w", ws.root, stmt)
        assert code == EXIT_USAGE, (stmt, out, err)
        assert "refused" in err and "only reads" in err, (stmt, err)
    assert snapshot(ws.root) == before
    assert list(outside.iterdir()) == []
    n = json.loads(cli("sql", "-w", ws.root, "SELECT count(*) AS n FROM annotations", "--json")[1])
    assert n == [{"n": 12}]


def test_refusal_names_the_statement_and_the_reason(ws, tmp_path):
    code, _, err = cli("sql", "-w", ws.root, f"COPY annotations TO '{tmp_path}/x.csv'")
    assert code == EXIT_USAGE
    assert "COPY annotations TO" in err and "COPY writes files" in err and "duckdb ws/catalog.duckdb" in err
    with pytest.raises(RefusedStatement, match="INSTALL / LOAD add extensions"):
        check_read_only(duckdb.connect(), "SELECT 1; INSTALL httpfs")


def test_reads_over_tables_views_and_metadata_still_work(ws):
    ok = [
        "SELECT image_id, count(*) FROM annotations GROUP BY 1 ORDER BY 1",
        "FROM objects LIMIT 2",
        "WITH a AS (SELECT * FROM annotations) SELECT count(*) FROM a",
        "SELECT * FROM annotation_status",
        "VALUES (1, 'a')",
        "DESCRIBE annotations",
        "SHOW TABLES",
        "SUMMARIZE SELECT area FROM annotations",
        "PRAGMA table_info('annotations')",
        "PRAGMA show_tables",
        "EXPLAIN SELECT * FROM annotations",
        "EXPLAIN ANALYZE SELECT count(*) FROM images",
        "/* leading comment */ SELECT 1 AS one -- and a trailing one",
        "SELECT 1; SELECT 2 AS two",
        "SELECT * FROM pragma_table_info('images')",
    ]
    for q in ok:
        code, out, err = cli("sql", "-w", ws.root, q, "--json")
        assert code == EXIT_OK, (q, err)
        assert json.loads(out), q
    assert read_only_query(ws, "SELECT 1; SELECT 2 AS two").to_pylist() == [{"two": 2}]


def test_files_under_the_workspace_are_readable_others_are_not(ws, tmp_path):
    part = ws.parts("annotations")[0]
    code, out, err = cli("sql", "-w", ws.root, f"SELECT count(*) AS n FROM read_parquet('{part}')", "--json")
    assert code == EXIT_OK, err
    assert json.loads(out) == [{"n": 12}]
    outside = tmp_path / "elsewhere.parquet"
    duckdb.connect().execute(f"COPY (SELECT 1 AS a) TO '{outside}' (FORMAT parquet)")
    for q in ("SELECT * FROM read_csv('/etc/passwd', sep = ':')", f"SELECT * FROM '{outside}'",
              f"SELECT * FROM read_text('{ws.root}/../elsewhere.parquet')", "SELECT * FROM glob('/etc/*')",
              "SELECT * FROM read_parquet('https://example.com/x.parquet')"):
        code, out, err = cli("sql", "-w", ws.root, q)
        assert code == EXIT_USAGE, (q, out)
        assert "reads files under the workspace" in err, (q, err)
        assert "root:" not in out
