"""The planner: the expected input key of every (stage, shard), compared with the run records.

A key fingerprints the stage's version, its config section (and the other sections it declares
in ``reads_config``), the keys of the stages it runs after and the ingest batches of the shard. A
run skips records whose key matches, redoes failed, missing, stale and corrupt ones, and
``--force`` redoes all. Table stages also fingerprint the parts of the tables they read (name,
size, mtime), so data written outside the engine (imported priors, LLM estimates) makes them stale
too. Shard stages fingerprint the parts of their input tables that no stage wrote (``datagen
candidates import`` writes ``candidates_raw`` parts of its own), per shard, so an import makes the
shards it touched stale.

``corrupt``: a part the shard wrote (an output, its ``errors`` or ``stage_runs`` part) is damaged or
missing (:mod:`datagen.engine.damage`: size against its recorded checksum, Parquet footer), a finished
shard lacks one of its output parts, or ``datagen verify`` marked its record ``corrupt`` (a checksum
mismatch, a damaged artifact). Shards downstream of a corrupt one are ``stale``. Damaged parts that no
stage writes (ingested rows, user priors) make the planner refuse (:class:`DamagedWorkspaceError`),
unless it is only reporting (``status``): then the views leave those parts out.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import duckdb
import pyarrow as pa

from datagen.config import Config
from datagen.engine.contract import STAGES, TABLE_SHARD, Stage, get_stage
from datagen.engine.damage import Damage, DamagedWorkspaceError, scan
from datagen.engine.graph import upstream, upstream_closure
from datagen.engine.records import fingerprint
from datagen.plugins import installed_stage_modules
from datagen.store import Workspace
from schemas import TABLES

STATES = ("done", "stale", "failed", "missing", "corrupt")
PLANNER_TABLES = ("images", "annotations", "image_sources")  # what the shards and their ingest keys come from
_SHARD_SUFFIX = re.compile(r"-(\d{6})\.parquet$")


class Planner:
    """Computes the expected input key of every (stage, shard) and compares with the records."""

    def __init__(self, ws: Workspace, config: Config, report_only: bool = False,
                 damage: list[Damage] | None = None):
        self.ws = ws
        self.config = config
        self.damage: list[Damage] = list(damage) if damage is not None else scan(ws)
        self._records: dict[str, dict[int, dict]] | None = None
        self._parts: dict[str, set[str]] = {}
        self._affected: dict[str, set[int]] | None = None
        try:
            self._load()
        except (duckdb.Error, pa.ArrowException, OSError):
            # A part the quick check passed does not read (damaged inside, same size): find it by its
            # checksum, then plan without it.
            found = scan(ws, full=True, tables=[*PLANNER_TABLES, "stage_runs"])
            self.damage += [d for d in found if d.path not in {x.path for x in self.damage}]
            self._load()
        blocking = [d for d in self.damage if d.owner in ("ingest", "other")]
        if blocking and not report_only:
            raise DamagedWorkspaceError(ws.root, blocking)
        self._cache: dict[tuple[str, int], str] = {}
        self._external: dict[str, dict[int, str]] = {}

    def _load(self) -> None:
        """The shards and their ingest batches, and every run record, from the parts that are not damaged."""
        # Views and reads leave damaged parts out (the schema part is written again on open instead).
        self.skip = {d.path for d in self.damage if d.owner != "schema" and d.path.exists()}
        self._damaged: dict[str, set[int]] = {}
        for d in self.damage:
            if d.owner == "stage" and d.stage is not None and d.shard is not None:
                self._damaged.setdefault(d.stage, set()).add(d.shard)
        con = self.ws.connect(skip=self.skip)
        try:
            rows = con.execute(
                "SELECT shard, list(DISTINCT ingest_batch ORDER BY ingest_batch) FROM ("
                " SELECT shard, ingest_batch FROM images UNION ALL"
                " SELECT shard, ingest_batch FROM annotations UNION ALL"
                " SELECT shard, ingest_batch FROM image_sources) GROUP BY shard ORDER BY shard"
            ).fetchall()
        finally:
            con.close()
        self.shards: list[int] = [int(r[0]) for r in rows]
        self._ingest_key = {int(r[0]): fingerprint(r[1]) for r in rows}
        self._records = {}
        for r in self.ws.read("stage_runs", skip=self.skip).to_pylist():
            self._records.setdefault(r["stage"], {})[r["shard"]] = r

    def config_hash(self, stage: type[Stage]) -> str:
        section = self.config.section_hash(stage.config_section) if stage.config_section else ""
        extra = [self.config.section_hash(s) for s in stage.reads_config]
        return fingerprint(stage.version, section, self.config.workspace.seed, *([extra] if extra else []))

    def external_parts(self, table: str) -> dict[int, str]:
        """shard -> fingerprint (names, sizes, mtimes) of the parts of a partitioned table that no
        registered stage wrote (their names do not start with ``<stage>-``), e.g. imported candidates."""
        if table not in self._external:
            writers = tuple(f"{n}-" for n in STAGES)
            per: dict[int, list] = {}
            for p in self.ws.parts(table):
                m = _SHARD_SUFFIX.search(p.name)
                if m is None or p.name.startswith(writers):
                    continue
                st = p.stat()
                per.setdefault(int(m.group(1)), []).append((p.name, st.st_size, st.st_mtime_ns))
            self._external[table] = {k: fingerprint(sorted(v)) for k, v in per.items()}
        return self._external[table]

    def key(self, stage_name: str, shard: int) -> str:
        ck = (stage_name, shard)
        if ck in self._cache:
            return self._cache[ck]
        stage = get_stage(stage_name)
        if stage.kind == "table":
            ups = [self.table_input_key(u) for u in upstream(stage_name)]
            key = fingerprint(stage_name, self.config_hash(stage), ups, sorted(self._ingest_key.items()),
                              [self.parts_fingerprint(t, stage_name) for t in stage.inputs if t in TABLES])
        else:
            ups = [self.key(u, shard) if get_stage(u).kind == "shard" else self.table_input_key(u)
                   for u in upstream(stage_name)]
            external = [(t, ext) for t in stage.inputs if t in TABLES and TABLES[t].partitioned
                        and (ext := self.external_parts(t).get(shard))]
            # Only shards with such parts get the extra term: other keys stay what they were.
            key = fingerprint(stage_name, self.config_hash(stage), ups, self._ingest_key.get(shard, ""),
                              *([external] if external else []))
        self._cache[ck] = key
        return key

    def parts_fingerprint(self, table: str, own_stage: str) -> str:
        """Names, sizes and mtimes of a table's parts, except those ``own_stage`` writes itself.

        Table stages also read tables written outside any stage (priors imported by a user, LLM
        estimates): a change there must make them stale, though no config or upstream key moved."""
        parts = [p for p in self.ws.parts(table) if not p.name.startswith(f"{own_stage}-")]
        return fingerprint([(p.name, (st := p.stat()).st_size, st.st_mtime_ns) for p in parts])

    def table_input_key(self, stage_name: str) -> str:
        """The fingerprint of everything a stage produced: one key for a table stage, all shards otherwise."""
        stage = get_stage(stage_name)
        if stage.kind == "table":
            return self.key(stage_name, TABLE_SHARD)
        return fingerprint([self.key(stage_name, s) for s in self.shards])

    def records(self, stage_name: str) -> dict[int, dict]:
        """shard -> the stage's run record (damaged ``stage_runs`` parts are left out: their shards are
        corrupt)."""
        return dict((self._records or {}).get(stage_name, {}))

    def _part_names(self, table: str) -> set[str]:
        if table not in self._parts:
            self._parts[table] = {p.name for p in self.ws.table_dir(table).glob("*.parquet")}
        return self._parts[table]

    def corrupt_shards(self, stage_name: str) -> set[int]:
        """Shards of a stage whose parts are damaged or missing, or whose record says ``corrupt``."""
        stage = get_stage(stage_name)
        out = set(self._damaged.get(stage_name, set()))
        for s, r in self.records(stage_name).items():
            if r["status"] == "corrupt":
                out.add(s)
            elif r["status"] == "ok" and stage.kind == "shard":
                # execute_shard writes a part of every output table, empty ones too.
                name = f"{stage_name}-{s:06d}.parquet"
                if any(name not in self._part_names(m.table_name) for m in stage.outputs):
                    out.add(s)
        return out

    def upstream_damage(self) -> dict[str, set[int]]:
        """stage -> its shards downstream of a corrupt shard (through any number of stages)."""
        if self._affected is None:
            order = pipeline_order(self.config)
            own = {n: self.corrupt_shards(n) for n in order}
            self._affected = propagate(own, order, self.shards)
        return self._affected

    def shard_states(self, stage_name: str, recs: dict[int, dict] | None = None) -> dict[int, str]:
        """shard -> done | stale | failed | missing | corrupt."""
        stage = get_stage(stage_name)
        recs = self.records(stage_name) if recs is None else recs
        shards = [TABLE_SHARD] if stage.kind == "table" else self.shards
        corrupt = self.corrupt_shards(stage_name)
        out = {}
        for s in shards:
            r = recs.get(s)
            if r is not None and r["status"] not in ("ok", "corrupt"):
                out[s] = "failed"
            elif s in corrupt:
                out[s] = "corrupt"
            elif r is None:
                out[s] = "missing"
            elif r["input_key"] != self.key(stage_name, s) or s in self.upstream_damage().get(stage_name, ()):
                out[s] = "stale"
            else:
                out[s] = "done"
        return out


def propagate(own: dict[str, set[int]], order: list[str], shards: list[int]) -> dict[str, set[int]]:
    """The shards of each stage of ``order`` (dependency order) computed from the shards in ``own``
    (stage -> shards), directly or through other stages: the same shard of a shard stage, every shard
    below a table stage, the one run of a table stage. A stage's own shards are not included."""
    affected: dict[str, set[int]] = {}
    for n in order:
        kind = get_stage(n).kind
        hit: set[int] = set()
        for u in upstream(n):
            src = own.get(u, set()) | affected.get(u, set())
            if not src:
                continue
            if kind == "table":
                hit.add(TABLE_SHARD)
            elif get_stage(u).kind == "table":
                hit |= set(shards)
            else:
                hit |= src
        affected[n] = hit
    return affected


def workspace_stages(config: Config | None = None) -> list[str]:
    """The registered stages a workspace runs: the installed ones (entry points) and, with a config,
    those of the modules its ``workspace.plugins`` lists. The registry is per process, and a process
    that opened several workspaces (tests, notebooks) may hold stages another one lacks."""
    modules = set(installed_stage_modules())
    if config is not None:
        modules |= set(config.workspace.plugins)
    return [n for n, cls in STAGES.items()
            if cls.__module__ in modules or cls.__module__.split(".")[0] in modules]


def pipeline_order(config: Config | None = None) -> list[str]:
    """Every stage of the workspace in dependency order (ties by registration order)."""
    return upstream_closure(workspace_stages(config))


def until_closure(name: str) -> list[str]:
    """``run --until NAME``: NAME, everything before it, and nothing after."""
    return upstream_closure([name])


@dataclass
class PlannedStage:
    """One stage of a plan: which shards would run and why (state -> shard count)."""

    stage: str
    kind: str
    shards_to_run: int
    shards: int
    reasons: dict[str, int]

    @property
    def reason(self) -> str:
        return ", ".join(f"{v} {k}" for k, v in self.reasons.items()) or "up to date"

    def describe(self) -> str:
        """"select (stale)" for a table stage, "candidates (2 missing, 1 stale of 4 shards)" for a shard stage."""
        if self.kind == "table":
            return f"{self.stage} ({', '.join(self.reasons)})"
        return f"{self.stage} ({self.reason} of {self.shards} shards)"

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "shards_to_run": self.shards_to_run, "reason": self.reason}


def plan(ws: Workspace, stages: Iterable[str], config: Config, force: Iterable[str] = ()) -> list[PlannedStage]:
    """What ``run_stages`` would do for ``stages`` (dependency order) now: per stage, the shards it
    would run, counted by state (missing, stale, failed; ``forced`` for finished shards of a stage
    named in ``force``). A stage downstream of a changed one is already stale: its key holds the
    upstream keys."""
    planner = Planner(ws, config)
    force = set(force)
    out = []
    for name in stages:
        states = planner.shard_states(name)
        reasons: dict[str, int] = {}
        for st in states.values():
            if st == "done" and name in force:
                st = "forced"
            if st != "done":
                reasons[st] = reasons.get(st, 0) + 1
        out.append(PlannedStage(name, get_stage(name).kind, sum(reasons.values()), len(states), reasons))
    return out
