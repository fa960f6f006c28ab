"""Damaged table parts: what a scan of ``tables/`` finds, and who can write each part again.

Every committed part has a size and sha256 sidecar (:mod:`datagen.partsums`). :func:`scan` checks
every part of every table, quickly (size, Parquet magic and footer: what ``status`` and every run do;
results are cached per file state, so repeated planners pay a stat per part) or fully (the checksum;
``datagen verify``). A part is owned by whoever writes it, read from its name:

* ``<stage>-<shard>.parquet`` / ``<stage>-table.parquet`` (outputs, ``errors``, ``stage_runs``): that
  stage's shard. The planner reports the shard ``corrupt`` and a run redoes it.
* ``ingest-<batch>[-<n>].parquet``: an ingest batch. No stage can recompute ingested rows, so a run
  refuses (:class:`DamagedWorkspaceError`); ``datagen verify --repair`` sets the batch aside and says
  which file to ingest again.
* ``_schema.parquet``: the zero-row schema part; the store writes it again on the next open.
* anything else (user and LLM size priors, parts of plugins that do not follow the naming): ``other``;
  a run refuses, ``verify --repair`` sets it aside and names the command that writes it again.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagen import partsums
from datagen.engine.contract import STAGES, TABLE_SHARD
from datagen.store import EMPTY_PART, Workspace, WorkspaceError

STAGE_PART_RE = re.compile(r"^(?P<stage>[A-Za-z0-9_.]+)-(?P<shard>\d{6}|table)\.parquet$")
INGEST_PART_RE = re.compile(r"^ingest-(?P<batch>[^-]+)(?:-\d+)?\.parquet$")


@dataclass(frozen=True)
class Damage:
    """One damaged (or missing) part: its table, path, what is wrong, and its owner.

    ``owner`` is ``stage`` (``stage``, ``shard``; ``shard`` -1 for a table stage), ``ingest``
    (``batch``), ``schema`` or ``other``. ``note`` is the part's sidecar (ingest parts record their
    batch, kind, source, file and split there). ``record_only``: the part decodes but its checksum
    record is unreadable; ``intact_file``: the file is fine, what is wrong is what the shard lacks
    (an output part) or what its record says (``corrupt``) (``verify`` only, both).
    """

    table: str
    path: Path
    problem: str
    owner: str
    stage: str | None = None
    shard: int | None = None
    batch: str | None = None
    note: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)
    record_only: bool = False
    intact_file: bool = False

    def rel(self, root: Path) -> str:
        try:
            return str(self.path.relative_to(root))
        except ValueError:
            return str(self.path)

    def whose(self) -> str:
        """Who wrote the part, in words."""
        if self.owner == "stage":
            return (f"the {self.stage} stage's output" if self.shard == TABLE_SHARD
                    else f"shard {self.shard} of the {self.stage} stage")
        if self.owner == "ingest":
            what = " ".join(str(self.note[k]) for k in ("kind", "file") if self.note.get(k))
            return f"ingested rows of batch {self.batch}" + (f" ({what})" if what else "")
        if self.owner == "schema":
            return "the table's schema part"
        return "written outside the stages"

    def describe(self, root: Path) -> str:
        return f"{self.rel(root)}: {self.problem} ({self.whose()})"


def owner_of(table: str, name: str) -> tuple[str, str | None, int | None, str | None]:
    """(owner, stage, shard, batch) of a part, from its file name."""
    if name == EMPTY_PART:
        return "schema", None, None, None
    if (m := INGEST_PART_RE.match(name)) is not None:
        return "ingest", None, None, m.group("batch")
    if (m := STAGE_PART_RE.match(name)) is not None and m.group("stage") in STAGES:
        shard = TABLE_SHARD if m.group("shard") == "table" else int(m.group("shard"))
        return "stage", m.group("stage"), shard, None
    return "other", None, None, None


class DamagedWorkspaceError(WorkspaceError):
    """Parts no stage can write again are damaged: the command refuses to build on them."""

    def __init__(self, root: Path, damage: list[Damage]):
        self.root = root
        self.damage = damage
        shown = "; ".join(d.describe(root) for d in damage[:5])
        more = f"; and {len(damage) - 5} more" if len(damage) > 5 else ""
        super().__init__(
            f"{len(damage)} damaged parts that no stage can recompute: {shown}{more}. Run `datagen verify -w "
            f"{root} --repair`: it sets them aside and says what to ingest or import again")


# (path, size, mtime_ns, sidecar size, sidecar mtime_ns) -> (problem, note), per kind of check. A
# rewritten part or sidecar has another key, so a cached answer is never stale.
_QUICK: dict[tuple, tuple[str | None, dict[str, Any]]] = {}
_FULL: dict[tuple, tuple[str | None, dict[str, Any]]] = {}
RECORD_ONLY = "its checksum record is unreadable (the part itself decodes)"


def _entries(d: Path, suffix: str) -> dict[str, os.stat_result]:
    try:
        with os.scandir(d) as it:
            return {e.name: e.stat() for e in it if e.name.endswith(suffix) and e.is_file()}
    except FileNotFoundError:
        return {}


def table_dirs(ws: Workspace) -> list[Path]:
    try:
        return sorted(p for p in ws.tables_dir.iterdir() if p.is_dir())
    except FileNotFoundError:
        return []


def scan(ws: Workspace, full: bool = False, tables: list[str] | None = None) -> list[Damage]:
    """Every damaged or missing part of the workspace's tables (``tables``: only those).

    Quick by default (size against the sidecar, Parquet magic and footer length); ``full`` also
    compares every part's sha256 with its sidecar and decodes parts that have none.
    """
    out: list[Damage] = []
    for d in table_dirs(ws):
        if tables is not None and d.name not in tables:
            continue
        parts = _entries(d, ".parquet")
        sides = {n.removesuffix(".json"): st for n, st in _entries(d / partsums.SUMS_DIR, ".parquet.json").items()}
        for name in sorted(parts.keys() | sides.keys()):
            path = d / name
            st, sst = parts.get(name), sides.get(name)
            key = (str(path), st and st.st_size, st and st.st_mtime_ns, sst and sst.st_size, sst and sst.st_mtime_ns)
            if full and key not in _FULL:
                side = partsums.read_sidecar(path) if sst is not None else None
                problem = (partsums.full_problem(path, side) if st is not None
                           else partsums.quick_problem(path, None, side))
                if problem is None and sst is not None and side is None:
                    problem = RECORD_ONLY
                _FULL[key] = (problem, side or {})
            if key in _FULL:  # a full check of this very file state outranks the quick one
                problem, note = _FULL[key]
            else:
                if key not in _QUICK:
                    side = partsums.read_sidecar(path) if sst is not None else None
                    problem = partsums.quick_problem(path, st.st_size if st is not None else None, side)
                    _QUICK[key] = (problem, (side or {}) if problem else {})
                problem, note = _QUICK[key]
            record_only = problem == RECORD_ONLY
            if problem is None:
                continue
            owner, stage, shard, batch = owner_of(d.name, name)
            if owner == "ingest" and note.get("ingest_batch"):
                batch = str(note["ingest_batch"])
            out.append(Damage(d.name, path, problem, owner, stage, shard, batch, dict(note), record_only))
    return out


def unrecorded_parts(ws: Workspace) -> list[Path]:
    """Parts with no checksum sidecar (written before checksums existed, or by a crash between rename
    and sidecar); ``verify --repair`` records theirs once they decode."""
    out = []
    for d in table_dirs(ws):
        sides = _entries(d / partsums.SUMS_DIR, ".parquet.json")
        out += [d / n for n in sorted(_entries(d, ".parquet")) if f"{n}.json" not in sides]
    return out
