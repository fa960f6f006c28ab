"""``datagen verify [--repair]``: check every table part and artifact in full; repair what can be.

:func:`verify` compares every part's sha256 with the one recorded when it was committed
(:mod:`datagen.partsums`; parts without a record are decoded instead), checks each content-addressed
artifact against the hash in its name, and each finished shard's output parts. :func:`repair`, under
the workspace lock, then does what each damaged file's owner allows, moving every damaged file to
``ws/quarantine/<time>/`` (never deleting it):

* a stage's part, or an artifact a stage wrote: its shard's run record is marked ``corrupt`` and the
  stages are run again (what ``datagen run --stage NAME`` would run), which redoes exactly those
  shards and makes everything downstream of them stale (a later ``datagen run`` redoes that);
* the schema part of a table: written again;
* the builtin size priors: loaded again from the builtin file;
* an ingest batch: ingested rows cannot be recomputed. The batch is set aside whole (every table's
  part of it, so that no half batch stays), with the later batches that build on its images (their
  rows would point at images that are gone), and the stage outputs of shards left without images.
  The report names each file to ingest again, in order; the next ``datagen run`` redoes what the
  remaining shards need;
* user or LLM size priors, and parts written outside the stages: set aside; the report names the
  command that writes them again (``priors import FILE``, ``priors estimate``: cached replies cost
  nothing).

The repair is successful (``ok``) when nothing is left for the user to do.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from datagen import partsums
from datagen.engine.contract import STAGES, TABLE_SHARD
from datagen.engine.damage import Damage, owner_of, scan, table_dirs, unrecorded_parts
from datagen.engine.graph import upstream_closure
from datagen.engine.planner import Planner
from datagen.engine.records import rewrite_record
from datagen.engine.runner import RunReport, run_stages
from datagen.lock import workspace_lock
from datagen.priors.table import PART_OF_ORIGIN
from datagen.sqltext import sql_str
from datagen.store import Workspace
from schemas import PriorOrigin

QUARANTINE_DIR = "quarantine"
_ARTIFACT_NAME = re.compile(r"^[0-9a-f]{32}$")


@dataclass
class ArtifactDamage:
    path: Path
    problem: str


@dataclass
class VerifyReport:
    """What :func:`verify` found (and :func:`repair` did). ``unresolved``: what is left for the user."""

    root: Path
    parts: int = 0
    artifacts: int = 0
    unrecorded: int = 0
    damage: list[Damage] = field(default_factory=list)
    artifact_damage: list[ArtifactDamage] = field(default_factory=list)
    actions: list[str] = field(default_factory=list)
    unresolved: list[str] = field(default_factory=list)
    run: RunReport | None = None
    quarantine: Path | None = None

    @property
    def clean(self) -> bool:
        return not self.damage and not self.artifact_damage

    @property
    def ok(self) -> bool:
        """Clean, or every damage repaired."""
        return not self.unresolved and (self.clean or bool(self.actions))

    def lines(self) -> list[str]:
        out = [d.describe(self.root) for d in self.damage]
        out += [f"{self.rel(a.path)}: {a.problem} (artifact)" for a in self.artifact_damage]
        return out

    def rel(self, p: Path) -> str:
        try:
            return str(p.relative_to(self.root))
        except ValueError:
            return str(p)


def artifact_problem(path: Path) -> str | None:
    """A content-addressed artifact (``artifacts/<kind>/<xx>/<blake2b-128 hex><suffix>``) whose bytes
    no longer hash to its name is damaged."""
    h = hashlib.blake2b(digest_size=16)
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
    except OSError as e:
        return f"unreadable: {e.strerror or e}"
    name = path.name.split(".", 1)[0]
    if h.hexdigest() != name:
        return f"content hash {h.hexdigest()[:12]}... does not match its name (damaged after it was written)"
    return None


def _artifacts(ws: Workspace) -> list[Path]:
    if not ws.artifacts_dir.exists():
        return []
    return sorted(p for p in ws.artifacts_dir.rglob("*") if p.is_file() and _ARTIFACT_NAME.match(p.name.split(".")[0]))


def verify(ws: Workspace, artifacts: bool = True, progress: Callable[[str], None] | None = None) -> VerifyReport:
    """Check every part (sha256 against its record, or a full decode) and every artifact."""
    rep = VerifyReport(ws.root)
    if progress:
        progress("checking table parts")
    rep.damage = scan(ws, full=True)
    rep.parts = sum(1 for d in table_dirs(ws) for _ in d.glob("*.parquet"))
    damaged = {d.path for d in rep.damage}
    rep.unrecorded = sum(1 for p in unrecorded_parts(ws) if p not in damaged)
    # A finished shard without one of its output parts (deleted with its checksum record), or one a
    # previous verify marked corrupt and no run has redone yet.
    planner = Planner(ws, ws.config(), report_only=True, damage=rep.damage)
    seen = {(d.stage, d.shard) for d in rep.damage if d.owner == "stage"}
    for name in STAGES:
        for s in sorted(planner.corrupt_shards(name)):
            rec = planner.records(name).get(s)
            if (name, s) in seen or rec is None:
                continue
            part = f"{name}-{s:06d}.parquet" if s != TABLE_SHARD else f"{name}-table.parquet"
            problem = ("finished, but one of its output parts is missing" if rec["status"] == "ok"
                       else f"marked corrupt: {rec['message']}")
            rep.damage.append(Damage("stage_runs", ws.table_dir("stage_runs") / part, problem, "stage", name, s,
                                     intact_file=True))
    if artifacts:
        if progress:
            progress("checking artifacts")
        files = _artifacts(ws)
        rep.artifacts = len(files)
        rep.artifact_damage = [ArtifactDamage(p, pr) for p in files if (pr := artifact_problem(p)) is not None]
    return rep


class _Quarantine:
    """Moves damaged files under ``ws/quarantine/<time>/`` keeping their workspace-relative paths."""

    def __init__(self, ws: Workspace):
        self.ws = ws
        self.dir = ws.root / QUARANTINE_DIR / dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        self.moved = 0

    def move(self, path: Path) -> None:
        for p in (partsums.sidecar_path(path), path):
            if p.exists():
                dest = self.dir / p.relative_to(self.ws.root)
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(p, dest)
                self.moved += 1


def _mark_corrupt(ws: Workspace, planner: Planner, stage: str, shard: int, why: str) -> None:
    rec = planner.records(stage).get(shard)
    if rec is not None and rec["status"] == "ok":
        rewrite_record(ws, {**rec, "status": "corrupt", "message": why[:2000]})


def _artifact_owners(ws: Workspace, planner: Planner, bad: list[str]) -> set[tuple[str, int]]:
    """(stage, shard) of every row that names one of the ``bad`` artifacts (workspace-relative paths),
    through any ``*_artifact`` column of any table."""
    from schemas import TABLES, arrow_schema, table_model

    out: set[tuple[str, int]] = set()
    con = ws.connect(skip=planner.skip)
    try:
        con.execute("CREATE TEMP TABLE bad_artifacts AS SELECT unnest(?::VARCHAR[]) AS rel", [bad])
        for table in TABLES:
            cols = [f.name for f in arrow_schema(table_model(table)) if f.name.endswith("_artifact")]
            for col in cols:
                files = [f for f in sorted(ws.table_dir(table).glob("*.parquet")) if f not in planner.skip]
                src = "[" + ", ".join(sql_str(f) for f in files) + "]"
                rows = con.execute(
                    f"SELECT DISTINCT filename FROM read_parquet({src}, filename = true) "
                    f"WHERE {col} IN (SELECT rel FROM bad_artifacts)").fetchall()
                for (fn,) in rows:
                    owner, stage, shard, _ = owner_of(table, Path(fn).name)
                    if owner == "stage" and stage is not None and shard is not None:
                        out.add((stage, shard))
    finally:
        con.close()
    return out


def _batch_info(ws: Workspace, planner: Planner, batch: str, notes: dict[str, dict]) -> dict:
    info = dict(notes.get(batch, {}))
    try:
        rows = ws.read("ingest_batches", "ingest_batch = ?", [batch], skip=planner.skip).to_pylist()
    except Exception:  # noqa: BLE001 - the marker itself may be what is damaged
        rows = []
    if rows:
        info = {**{k: rows[0][k] for k in ("kind", "source", "file")}, **info}
    return info


def _dependent_batches(ws: Workspace, planner: Planner, batches: set[str]) -> set[str]:
    """The later batches whose rows point at images the ``batches`` added (transitively)."""
    con = ws.connect(skip=planner.skip)
    try:
        all_batches = sorted({b for (b,) in con.execute(
            "SELECT ingest_batch FROM images UNION SELECT ingest_batch FROM image_sources "
            "UNION SELECT ingest_batch FROM annotations").fetchall()})
        out = set(batches)
        changed = True
        while changed:
            changed = False
            first = min(out)
            later = [b for b in all_batches if b > first and b not in out]
            if not later:
                break
            images = [r[0] for r in con.execute(
                "SELECT image_id FROM images WHERE list_contains(?, ingest_batch)", [sorted(out)]).fetchall()]
            if images:
                rows = con.execute(
                    "SELECT DISTINCT ingest_batch FROM (SELECT ingest_batch, image_id FROM image_sources UNION ALL "
                    "SELECT ingest_batch, image_id FROM annotations) WHERE list_contains(?, ingest_batch) "
                    "AND list_contains(?, image_id)", [later, images]).fetchall()
            else:
                # The batch's images part itself is unreadable: its shards say where its images were.
                shards = [r[0] for r in con.execute(
                    "SELECT DISTINCT shard FROM (SELECT ingest_batch, shard FROM image_sources UNION ALL "
                    "SELECT ingest_batch, shard FROM annotations) WHERE list_contains(?, ingest_batch)",
                    [sorted(out)]).fetchall()]
                if not shards:
                    rows = [(b,) for b in later]  # nothing says where: every later batch may build on it
                else:
                    rows = con.execute(
                        "SELECT DISTINCT ingest_batch FROM (SELECT ingest_batch, shard FROM image_sources UNION ALL "
                        "SELECT ingest_batch, shard FROM annotations) WHERE list_contains(?, ingest_batch) "
                        "AND list_contains(?, shard)", [later, shards]).fetchall()
            new = {r[0] for r in rows} - out
            if new:
                out |= new
                changed = True
    finally:
        con.close()
    return out


def _reingest_command(ws: Workspace, info: dict) -> str:
    kind = info.get("kind") or "coco"
    parts = [f"datagen ingest {kind} -w {ws.root} {info.get('file') or 'FILE'} --images DIR"]
    if kind == "omni3d":
        parts.append("[--depth DEPTH_DIR]")
    if info.get("source"):
        parts.append(f"--source {info['source']}")
    if info.get("split"):
        parts.append(f"--split {info['split']}")
    return " ".join(parts)


def repair(ws: Workspace, overrides: list[str] | None = None, executor: str | None = None,
           workers: int | None = None, progress: bool = False, wait: bool = False,
           say: Callable[[str], None] | None = None) -> VerifyReport:
    """Verify, then repair what the owners of the damaged files allow (module docstring). Holds the
    workspace lock (``wait``: wait for it)."""
    with workspace_lock(ws, wait=wait):
        return _repair(ws, overrides, executor, workers, progress, say)


def _repair(ws: Workspace, overrides: list[str] | None, executor: str | None, workers: int | None,
            progress: bool, say: Callable[[str], None] | None) -> VerifyReport:
    rep = verify(ws, progress=say)
    damaged = {d.path for d in rep.damage}
    unrecorded = [p for p in unrecorded_parts(ws) if p not in damaged]  # they decoded: record them
    for p in unrecorded:
        partsums.record(p)
    if unrecorded:
        rep.actions.append(f"recorded the checksums of {len(unrecorded)} parts that had none")
    if rep.clean:
        return rep
    q = _Quarantine(ws)
    rep.quarantine = q.dir
    config = ws.config(overrides)
    planner = Planner(ws, config, report_only=True, damage=[d for d in rep.damage if not d.intact_file])
    redo: set[str] = set()
    batches: dict[str, dict] = {}
    builtin = False
    for d in rep.damage:
        where = d.rel(ws.root)
        if d.record_only:
            partsums.record(d.path)
            rep.actions.append(f"{where}: recorded its checksum again")
        elif d.owner == "schema":
            q.move(d.path)
            ws.ensure_table(d.table)
            rep.actions.append(f"{where}: written again")
        elif d.owner == "stage" and d.stage is not None and d.shard is not None:
            if not d.intact_file:
                q.move(d.path)  # a damaged stage_runs part goes too: without its record the shard is missing
            _mark_corrupt(ws, planner, d.stage, d.shard, f"{where}: {d.problem}")
            redo.add(d.stage)
        elif d.owner == "ingest" and d.batch is not None:
            batches.setdefault(d.batch, d.note)
        elif d.table == "size_priors" and d.path.name in PART_OF_ORIGIN.values():
            origin = next(o for o, n in PART_OF_ORIGIN.items() if n == d.path.name)
            q.move(d.path)
            if origin == PriorOrigin.builtin:
                builtin = True
            elif origin == PriorOrigin.llm:
                rep.unresolved.append(f"{where} (LLM size priors) set aside: estimate them again with `datagen "
                                      f"priors estimate -w {ws.root}` (cached replies cost no request)")
            else:
                rep.unresolved.append(f"{where} (your size priors) set aside: import your priors file again with "
                                      f"`datagen priors import -w {ws.root} FILE`")
        else:
            q.move(d.path)
            rep.unresolved.append(f"{where} ({d.whose()}) set aside: whatever wrote it must write it again")
    if builtin:
        from datagen.priors.table import load_builtin_priors

        load_builtin_priors(ws, config)
        rep.actions.append("size_priors: loaded the builtin priors again")
    if rep.artifact_damage:
        rels = [rep.rel(a.path) for a in rep.artifact_damage]
        owners = _artifact_owners(ws, planner, rels)
        for a in rep.artifact_damage:
            q.move(a.path)
        for stage, shard in sorted(owners):
            _mark_corrupt(ws, planner, stage, shard, f"an artifact it wrote is damaged ({rels[0]} ...)")
            redo.add(stage)
        if not owners:
            rep.actions.append(f"{len(rels)} damaged artifacts set aside (no row names them)")
    if batches:
        _set_aside_batches(ws, planner, batches, q, rep)
    if redo:
        stages = upstream_closure(sorted(redo))
        if say:
            say(f"running {', '.join(stages)} to redo the damaged shards")
        rep.run = run_stages(ws, stages, overrides, executor=executor, workers=workers, progress=progress)
        redone = {s.stage: s.shards_run for s in rep.run.stages if s.stage in redo and s.shards_run}
        if redone:
            rep.actions.append("redone: " + ", ".join(f"{s} ({n} shards)" for s, n in sorted(redone.items())))
        if not rep.run.ok:
            for s in rep.run.stages:
                rep.unresolved += [f"failed {f}" for f in s.failures[:10]]
    left = [d for d in scan(ws) if d.owner != "schema"]
    rep.unresolved += [f"still damaged: {d.describe(ws.root)}" for d in left]
    return rep


def _set_aside_batches(ws: Workspace, planner: Planner, damaged: dict[str, dict], q: _Quarantine,
                       rep: VerifyReport) -> None:
    """Quarantine the damaged ingest batches, the later batches built on their images, and the stage
    parts of the shards they leave empty; say what to ingest again."""
    batches = _dependent_batches(ws, planner, set(damaged))
    infos = {b: _batch_info(ws, planner, b, damaged) for b in sorted(batches)}
    # Every part of every batch, in every table: a half batch would be worse than none.
    for d in table_dirs(ws):
        for p in sorted(d.glob("ingest-*.parquet")):
            owner, _, _, b = owner_of(d.name, p.name)
            if owner == "ingest" and (partsums.read_sidecar(p) or {}).get("ingest_batch", b) in batches:
                q.move(p)
        for side in sorted((d / partsums.SUMS_DIR).glob("ingest-*.parquet.json")):
            part = partsums.part_of_sidecar(side)
            owner, _, _, b = owner_of(d.name, part.name)
            if owner == "ingest" and b in batches:
                q.move(part)
    # Shards no image, source or annotation is left in: their stage outputs would be orphans.
    after = Planner(ws, ws.config(), report_only=True)
    present = set(after.shards)
    orphans = 0
    for d in table_dirs(ws):
        for p in sorted(d.glob("*.parquet")):
            owner, stage, shard, _ = owner_of(d.name, p.name)
            if owner == "stage" and shard is not None and shard != TABLE_SHARD and shard not in present:
                q.move(p)
                orphans += 1
    for b, info in infos.items():
        why = "damaged" if b in damaged else "built on the images of a damaged batch"
        what = f"{info['kind']} file {info['file']}" if info.get("file") else "its file is not recorded"
        rep.unresolved.append(f"ingest batch {b} ({why}; {what}) set aside in {rep.rel(q.dir)}: ingest it again: "
                              f"{_reingest_command(ws, info)}")
    if orphans:
        rep.actions.append(f"set aside {orphans} stage parts of shards left without images")
    rep.unresolved.append(f"then run the pipeline again (`datagen run -w {ws.root} --all`): shards that shared "
                          "images with the set-aside batches are stale")
