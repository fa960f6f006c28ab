"""The live state of an annotation study: batches, assignments and judgements, and their durable writes.

One process serves a study (uvicorn, one worker); every mutation happens on its event loop, so the state
needs no lock. What is written goes to the workspace's own tables of the app, ``assignments`` and
``judgements``, as append-only parts renamed into place (:meth:`Workspace.write_part`): a request is
answered only after its part is renamed, so an acknowledged answer survives ``kill -9``. Writes are
group-committed: the requests waiting while one part is written go into the next part together.

Tokens: an assignment's token is ``HMAC-SHA256(secret, assignment_id)`` (base64url), with a 256-bit
random secret kept in ``ws/annotation/secret`` (mode 0600). Only its SHA-256 is stored in
``assignments.token_hash``; the secret lets ``/start`` send a returning annotator back to the same
assignment after a restart without storing the token itself.
"""

from __future__ import annotations

import asyncio
import base64
import datetime as dt
import hashlib
import hmac
import os
import secrets
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from annotation_ui import rules
from annotation_ui.tasks_dir import BatchManifest, TasksDir
from datagen.config import Config
from datagen.store import Workspace
from schemas import rows_to_table
from schemas.human import AssignmentRow, JudgementRow

QUALITIES = ("good_fit", "acceptable", "unacceptable_3d", "unacceptable_2d")
Clock = Callable[[], dt.datetime]


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@dataclass
class Assignment:
    assignment_id: str
    batch_id: str
    annotator_id: str
    token_hash: str
    created_at: dt.datetime
    expires_at: dt.datetime
    completed: bool = False
    answers: dict[str, dict] = field(default_factory=dict)  # task_id -> judgement (as a dict)

    def expired(self, now: dt.datetime) -> bool:
        return not self.completed and now >= self.expires_at

    def read_only(self, now: dt.datetime) -> bool:
        return self.completed or self.expired(now)


@dataclass(frozen=True)
class StartOutcome:
    """What /start does: send to an assignment (token) or show a message (no work, not qualified)."""

    token: str | None = None
    message: str | None = None


class Study:
    def __init__(self, ws: Workspace, tasks: TasksDir, config: Config, clock: Clock = utcnow):
        self.ws = ws
        self.tasks = tasks
        self.cfg = config["annotation"]
        self.clock = clock
        self.secret = _load_secret(ws.root / "annotation" / "secret")
        self.assignments: dict[str, Assignment] = {}
        self.by_token_hash: dict[str, Assignment] = {}
        self.by_annotator: dict[str, list[Assignment]] = {}
        self._pending: dict[tuple[str, str], asyncio.Future] = {}
        self._queue: asyncio.Queue | None = None
        self._writer: asyncio.Task | None = None
        self.truth = rules.load_truth(ws, tasks)
        for name in ("assignments", "judgements"):
            ws.ensure_table(name)
        self._load()

    # -- loading ---------------------------------------------------------------------------------
    def _load(self) -> None:
        """Rebuild the state from the tables (after a restart or a kill, every acknowledged write is there)."""
        rows = self.ws.read("assignments").to_pylist()
        rows.sort(key=lambda r: (r["created_at"], r["state"] != "active"))
        for r in rows:
            a = self.assignments.get(r["assignment_id"])
            if a is None:
                if r["batch_id"] not in self.tasks.batches:
                    continue  # a batch no longer in DIR: kept in the table, not served
                a = Assignment(r["assignment_id"], r["batch_id"], r["annotator_id"], r["token_hash"],
                               r["created_at"], r["expires_at"])
                self._index(a)
            if r["state"] == "completed":
                a.completed = True
        for j in self.ws.read("judgements").to_pylist():
            a = self.assignments.get(j["assignment_id"])
            if a is not None:
                a.answers.setdefault(j["task_id"], j)

    def _index(self, a: Assignment) -> None:
        self.assignments[a.assignment_id] = a
        self.by_token_hash[a.token_hash] = a
        self.by_annotator.setdefault(a.annotator_id, []).append(a)

    # -- tokens ----------------------------------------------------------------------------------
    def token_for(self, assignment_id: str) -> str:
        mac = hmac.new(self.secret, b"assignment:" + assignment_id.encode(), hashlib.sha256).digest()
        return base64.urlsafe_b64encode(mac).rstrip(b"=").decode()

    def annotator_cookie(self, annotator_id: str) -> str:
        mac = hmac.new(self.secret, b"annotator:" + annotator_id.encode(), hashlib.sha256).digest()
        return base64.urlsafe_b64encode(mac).rstrip(b"=").decode()

    def resolve(self, token: str, cookie: str | None) -> Assignment | None:
        """The assignment of ``token`` when the request comes from its annotator (the cookie /start set);
        None for an unknown, tampered or foreign token (the caller answers one 404 for all)."""
        if len(token) > 128:
            return None
        a = self.by_token_hash.get(hashlib.sha256(token.encode()).hexdigest())
        if a is None or cookie is None:
            return None
        if not hmac.compare_digest(cookie.encode(), self.annotator_cookie(a.annotator_id).encode()):
            return None
        return a

    # -- the flow --------------------------------------------------------------------------------
    def batch(self, a: Assignment) -> BatchManifest:
        return self.tasks.batches[a.batch_id]

    def qualification(self, annotator_id: str) -> str:
        """``qualified`` | ``failed`` | ``pending`` (no completed screening batch yet); qualified when DIR
        holds no screening batch."""
        if not self.tasks.screening:
            return "qualified"
        done = [a for a in self.by_annotator.get(annotator_id, [])
                if a.completed and self.batch(a).kind == "screening"]
        if not done:
            return "pending"
        return "qualified" if any(self.screening_passed(a) for a in done) else "failed"

    def screening_passed(self, a: Assignment) -> bool:
        return rules.screening_passed(self.truth, self.batch(a), list(a.answers.values()))

    async def start(self, annotator_id: str) -> StartOutcome:
        now = self.clock()
        mine = self.by_annotator.get(annotator_id, [])
        open_ = [a for a in mine if not a.read_only(now)]
        if open_:
            return StartOutcome(token=self.token_for(open_[0].assignment_id))
        status = self.qualification(annotator_id)
        if status == "failed":
            return StartOutcome(message="Thank you for taking part. Your answers did not meet the qualification "
                                        "criteria, so no further batches are available to you.")
        if status == "pending":
            batch = rules.next_screening_batch(self.tasks.screening, mine)
        else:
            batch = rules.next_main_batch(self.tasks.main, annotator_id, self.assignments.values(), self.truth, now)
        if batch is None:
            return StartOutcome(message="Thank you: there is no batch left for you at the moment.")
        a = await self._create(annotator_id, batch.batch_id, now)
        return StartOutcome(token=self.token_for(a.assignment_id))

    async def _create(self, annotator_id: str, batch_id: str, now: dt.datetime) -> Assignment:
        aid = uuid.uuid4().hex
        a = Assignment(aid, batch_id, annotator_id, hashlib.sha256(self.token_for(aid).encode()).hexdigest(),
                       now, now + dt.timedelta(minutes=self.cfg.expiry_minutes))
        await self._write("assignments", self._assignment_row(a, "active"))
        self._index(a)
        return a

    def _assignment_row(self, a: Assignment, state: str) -> AssignmentRow:
        return AssignmentRow(assignment_id=a.assignment_id, batch_id=a.batch_id, annotator_id=a.annotator_id,
                             state=state, token_hash=a.token_hash, created_at=a.created_at,
                             expires_at=a.expires_at)

    def first_open_index(self, a: Assignment) -> int:
        for i, t in enumerate(self.batch(a).tasks):
            if t.task_id not in a.answers:
                return i
        return len(self.batch(a).tasks)

    async def submit(self, a: Assignment, index: int, choice: str | None, quality: str) -> tuple[dict, bool]:
        """Record the answer to task ``index``; (the judgement, whether this call wrote it). A task already
        answered returns its first judgement and writes nothing. The caller has validated the answer."""
        task = self.batch(a).tasks[index]
        key = (a.assignment_id, task.task_id)
        if task.task_id in a.answers:
            return a.answers[task.task_id], False
        pending = self._pending.get(key)
        if pending is not None:  # the same task submitted twice at once: the second waits for the first
            return await asyncio.shield(pending), False
        now = self.clock()
        if a.read_only(now):
            raise ReadOnly("this assignment has expired" if a.expired(now) else "this assignment is completed")
        fut = asyncio.get_running_loop().create_future()
        self._pending[key] = fut
        try:
            row = JudgementRow(judgement_id=_judgement_id(a.assignment_id, task.task_id),
                               assignment_id=a.assignment_id, task_id=task.task_id, annotator_id=a.annotator_id,
                               choice=choice, quality=quality, submitted_at=now)
            await self._write("judgements", row)
            row = row.model_dump()
            a.answers[task.task_id] = row
            fut.set_result(row)
        except BaseException as e:
            fut.set_exception(e)
            fut.exception()  # retrieved: a lone failure is not logged as never retrieved
            raise
        finally:
            del self._pending[key]
        if len(a.answers) == len(self.batch(a).tasks) and not a.completed:
            await self._write("assignments", self._assignment_row(a, "completed"))
            a.completed = True
        return row, True

    # -- durable writes --------------------------------------------------------------------------
    async def _write(self, table: str, row: AssignmentRow | JudgementRow) -> None:
        if self._queue is None:
            self._queue = asyncio.Queue()
            self._writer = asyncio.create_task(self._write_loop())
        fut = asyncio.get_running_loop().create_future()
        await self._queue.put((table, row, fut))
        await fut

    async def _write_loop(self) -> None:
        assert self._queue is not None
        while True:
            items = [await self._queue.get()]
            while not self._queue.empty():
                items.append(self._queue.get_nowait())
            for table in ("assignments", "judgements"):
                group = [(r, f) for t, r, f in items if t == table]
                if not group:
                    continue
                try:
                    await asyncio.to_thread(self._write_part, table, [r for r, _ in group])
                except Exception as e:  # noqa: BLE001 - every waiting request gets the error (a 500), none is lost silently
                    for _, f in group:
                        if not f.done():
                            f.set_exception(e)
                    continue
                for _, f in group:
                    if not f.done():
                        f.set_result(None)

    def _write_part(self, table: str, rows: list[AssignmentRow | JudgementRow]) -> None:
        data: pa.Table = rows_to_table(type(rows[0]), rows)
        stamp = utcnow().strftime("%Y%m%dT%H%M%S")
        self.ws.write_part(table, f"app-{stamp}-{uuid.uuid4().hex[:12]}.parquet", data,
                           note={"writer": "serve-annotation", "rows": len(rows)})

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.cancel()


class ReadOnly(RuntimeError):
    """An answer to a completed or expired assignment."""


def _judgement_id(assignment_id: str, task_id: str) -> str:
    """Stable per (assignment, task): a retry after a lost response names the same judgement."""
    return hashlib.blake2b(f"{assignment_id}\x00{task_id}".encode(), digest_size=16).hexdigest()


def _load_secret(path: Path) -> bytes:
    """The study's token secret: read it, or create it once (exclusively, so two servers agree)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        data = path.read_bytes()
        if len(data) < 32:
            raise RuntimeError(f"{path}: the annotation token secret is shorter than 32 bytes; remove it to make a "
                               "new one (every issued link stops working)") from None
        return data
    with os.fdopen(fd, "wb") as f:
        f.write(secrets.token_bytes(32))
        f.flush()
        os.fsync(f.fileno())
    return path.read_bytes()
