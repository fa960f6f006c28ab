"""Read-only SQL over a workspace (what `datagen sql` runs): reads pass, anything that writes is refused.

Two locks, each enough for what it covers:

- Statements are classified by DuckDB's own parser (``extract_statements`` gives each statement's
  type) before any runs: only reads pass — SELECT (with FROM-first, VALUES, DESCRIBE, SHOW, SUMMARIZE),
  EXPLAIN / EXPLAIN ANALYZE of a read, and the PRAGMAs that only report (``table_info``, ``show_tables``,
  ...). COPY, EXPORT, IMPORT, ATTACH, DETACH, INSTALL, LOAD, CREATE, DROP, ALTER, INSERT, UPDATE,
  DELETE, SET / RESET, CALL, PREPARE / EXECUTE, transactions, VACUUM, CHECKPOINT and every other PRAGMA
  are refused (:class:`RefusedStatement`) and nothing of the query runs.
- The connection is in memory (the catalog file is never opened, so no statement could change it),
  holds the workspace's views as temporary views, and is then locked: ``allowed_directories`` = the
  workspace, ``enable_external_access = false`` (no other file, no network, no extension install or
  load), no extension autoloading, and ``lock_configuration = true`` so no SET can undo it.
  ``read_csv('/etc/passwd')`` fails with DuckDB's permission error.

Writing stays possible with DuckDB itself: ``duckdb ws/catalog.duckdb``.
"""

from __future__ import annotations

import re

import duckdb
import pyarrow as pa

from datagen.sqltext import sql_str
from datagen.store import Workspace

# Statement types that only read. DESCRIBE, SHOW and SUMMARIZE parse as SELECT.
READ_TYPES = frozenset({"SELECT"})
# PRAGMAs that report and change nothing (the others set options, checkpoint or import databases).
READ_PRAGMAS = frozenset({
    "table_info", "show", "show_tables", "show_tables_expanded", "show_databases", "database_list",
    "database_size", "storage_info", "metadata_info", "version", "platform", "functions", "collations",
    "user_agent",
})
_COMMENTS = re.compile(r"\A(?:\s+|--[^\n]*(?:\n|\Z)|/\*.*?\*/)*", re.S)
_EXPLAIN = re.compile(r"EXPLAIN\s+(?:ANALY[SZ]E\s+)?(?:\([^()]*\)\s*)?", re.I)
_PRAGMA = re.compile(r"PRAGMA\s+([A-Za-z_][A-Za-z0-9_]*)", re.I)
_WHY = {
    "COPY": "COPY writes files", "EXPORT": "EXPORT writes files", "ATTACH": "ATTACH opens other databases",
    "DETACH": "DETACH changes the catalog", "LOAD": "INSTALL / LOAD add extensions",
    "CREATE": "CREATE changes the catalog", "DROP": "DROP changes the catalog",
    "ALTER": "ALTER changes the catalog", "INSERT": "INSERT writes rows", "UPDATE": "UPDATE writes rows",
    "DELETE": "DELETE writes rows", "SET": "SET / RESET change settings",
    "CALL": "CALL runs procedures (a table function reads with SELECT * FROM fn(...))",
    "MULTI": "this statement expands to several (PIVOT creates a type first)",
}


class RefusedStatement(ValueError):
    """A statement that `datagen sql` does not run because it could write (the message says which and why)."""


def _strip_comments(text: str) -> str:
    return text[_COMMENTS.match(text).end():]


def _short(text: str, n: int = 80) -> str:
    one = " ".join(text.split())
    return one if len(one) <= n else one[: n - 1] + "…"


def refusal(con: duckdb.DuckDBPyConnection, statement: duckdb.Statement) -> str | None:
    """Why ``statement`` may not run read-only, or None when it only reads."""
    text = _strip_comments(statement.query)
    try:
        kind = statement.type.name
    except ValueError:  # a statement type this duckdb's Python enum does not name (UPDATE EXTENSIONS)
        return "it is not a read"
    if kind in READ_TYPES:
        return None
    if kind == "EXPLAIN":
        m = _EXPLAIN.match(text)
        inner = con.extract_statements(text[m.end():]) if m else []
        if len(inner) != 1:
            return "EXPLAIN is allowed of one read only"
        why = refusal(con, inner[0])
        return None if why is None else f"EXPLAIN of a statement that is not a read: {why}"
    if kind == "PRAGMA":
        m = _PRAGMA.match(text)
        if m and m.group(1).lower() in READ_PRAGMAS:
            return None
        return (f"only the PRAGMAs that report are allowed ({', '.join(sorted(READ_PRAGMAS))})" if m
                else "IMPORT DATABASE writes the catalog")
    return _WHY.get(kind, f"{kind} statements are not reads")


def check_read_only(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Raise RefusedStatement unless every statement of ``sql`` only reads. Parse errors raise duckdb.Error."""
    statements = con.extract_statements(sql)
    if not statements:
        raise RefusedStatement("no statement to run")
    for s in statements:
        why = refusal(con, s)
        if why is not None:
            raise RefusedStatement(f"refused `{_short(_strip_comments(s.query))}`: {why}; `datagen sql` only reads "
                                   "(use `duckdb ws/catalog.duckdb` to write)")


def read_only_connection(ws: Workspace) -> duckdb.DuckDBPyConnection:
    """An in-memory connection with the workspace's views, locked to reading files under the workspace."""
    con = ws.connect()
    spill = ws.tmp_dir / "duckdb"
    con.execute(f"SET temp_directory = {sql_str(spill)}")
    # Order matters: the allowed directories first, then external access off, then the lock.
    con.execute(f"SET allowed_directories = [{sql_str(str(ws.root) + '/')}]")
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET allow_community_extensions = false")
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


def read_only_query(ws: Workspace, sql: str) -> pa.Table:
    """The result of the last statement of ``sql`` (reads only) as Arrow.

    Raises RefusedStatement (nothing ran) for a statement that could write, duckdb.Error for a query
    that fails (a file outside the workspace: duckdb.PermissionException).
    """
    con = read_only_connection(ws)
    try:
        check_read_only(con, sql)
        result = con.sql(sql)
        return result.to_arrow_table() if result is not None else pa.table({})
    finally:
        con.close()
