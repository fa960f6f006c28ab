"""DuckDB cache of chat-completion replies, keyed by a hash of everything that determines the reply.

A rerun of a stage sends nothing for requests it already answered, and ``offline=True`` runs can
replay a whole stage from this file. Only successful (and, with a schema, validated) replies are
stored, so a cached entry is always usable.

DuckDB allows one read-write process per file: give each process (e.g. each Ray worker) its own
cache file, or run the LLM calls of a stage from one process.
"""

from __future__ import annotations

import hashlib
import json
import threading
from pathlib import Path
from typing import Any

import duckdb

_SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS llm_cache (
    key VARCHAR PRIMARY KEY,
    model VARCHAR NOT NULL,
    request_json VARCHAR NOT NULL,
    response_json VARCHAR NOT NULL,
    created_at TIMESTAMP NOT NULL DEFAULT current_timestamp
)
"""


def canonical_json(obj: Any) -> str:
    """Deterministic JSON: sorted keys, no whitespace, no NaN (which has no canonical form)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def cache_key(model: str, messages: list[dict], schema: dict | None, params: dict) -> str:
    """sha256 hex of the canonical JSON of (model, messages, schema, params).

    ``base_url`` is deliberately not part of the key: moving a vLLM server to another host must not
    invalidate the cache; a different model name does.
    """
    payload = {"model": model, "messages": messages, "schema": schema, "params": params}
    return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()


class LLMCache:
    """Thread-safe key -> raw reply content store in one DuckDB file.

    One connection is shared and guarded by a lock: DuckDB connections must not be used from two
    threads at once, and the lookups are tiny next to an HTTP round trip.
    """

    def __init__(self, path: Path | str) -> None:
        """Open (creating if needed) the cache database at ``path``."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._con: duckdb.DuckDBPyConnection | None = duckdb.connect(str(self.path))
        self._con.execute(_SCHEMA_SQL)

    def _connection(self) -> duckdb.DuckDBPyConnection:
        if self._con is None:
            raise RuntimeError(f"LLMCache({self.path}) is closed")
        return self._con

    def get(self, key: str) -> str | None:
        """Raw reply content stored under ``key``, or None."""
        with self._lock:
            row = (
                self._connection()
                .execute("SELECT response_json FROM llm_cache WHERE key = ?", [key])
                .fetchone()
            )
        return None if row is None else str(row[0])

    def put(self, key: str, model: str, request: dict | str, response: str) -> None:
        """Store one reply. The first stored reply for a key wins; later ones are ignored."""
        request_json = request if isinstance(request, str) else canonical_json(request)
        with self._lock:
            self._connection().execute(
                "INSERT INTO llm_cache (key, model, request_json, response_json) VALUES (?, ?, ?, ?) "
                "ON CONFLICT DO NOTHING",
                [key, model, request_json, response],
            )

    def delete(self, key: str) -> None:
        """Drop one entry (e.g. a reply that no longer validates after a schema's validator changed)."""
        with self._lock:
            self._connection().execute("DELETE FROM llm_cache WHERE key = ?", [key])

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and self.get(key) is not None

    def __len__(self) -> int:
        with self._lock:
            row = self._connection().execute("SELECT count(*) FROM llm_cache").fetchone()
        return int(row[0]) if row else 0

    def close(self) -> None:
        """Close the connection; further use raises."""
        with self._lock:
            if self._con is not None:
                self._con.close()
                self._con = None

    def __enter__(self) -> LLMCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
