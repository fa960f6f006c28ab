"""The app's glue to the library's rules (``datagen.human``): screening, gold and reassignment, applied live.

The rules themselves live in ``datagen/human/`` so that ``datagen tasks ingest`` applies the same ones;
this module only turns the app's in-memory state into their arguments. What a task's answer is (its
gold flag, the correct letter of a screening task) is read from the workspace's ``tasks`` table and
never leaves the server.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from typing import TYPE_CHECKING

from annotation_ui.tasks_dir import BatchManifest, TasksDir
from datagen import human
from datagen.store import Workspace

if TYPE_CHECKING:
    from annotation_ui.study import Assignment


def load_truth(ws: Workspace, tasks: TasksDir) -> dict[str, dict]:
    """task_id -> its ``tasks`` row (as a dict), for the tasks DIR serves; raise naming the task when a
    served task is missing from the workspace (DIR built from another workspace)."""
    rows = {r["task_id"]: r for r in ws.read("tasks").to_pylist()}
    missing = [t.task_id for b in tasks.batches.values() for t in b.tasks if t.task_id not in rows]
    if missing:
        raise ValueError(f"{tasks.root}: {len(missing)} task(s) are not in the workspace {ws.root}'s tasks table "
                         f"(first: {missing[0]!r}); serve the DIR with the workspace that built it")
    return rows


def screening_passed(truth: dict[str, dict], batch: BatchManifest, answers: list[dict]) -> bool:
    return human.screening_passed([truth[t.task_id] for t in batch.tasks], answers)


def batch_discarded(truth: dict[str, dict], batch: BatchManifest, answers: list[dict]) -> bool:
    return human.batch_discarded([truth[t.task_id] for t in batch.tasks], answers)


def next_screening_batch(screening: list[BatchManifest], mine: list[Assignment]) -> BatchManifest | None:
    """The screening batch an annotator gets: the one they started before (an expired try), else the first."""
    if not screening:
        return None
    by_id = {b.batch_id: b for b in screening}
    for a in mine:
        if a.batch_id in by_id:
            return by_id[a.batch_id]
    return sorted(screening, key=lambda b: b.batch_id)[0]


def next_main_batch(main: list[BatchManifest], annotator_id: str, assignments: Iterable[Assignment],
                    truth: dict[str, dict], now: dt.datetime) -> BatchManifest | None:
    """The next main batch of a qualified annotator: one they never had, that has no accepted completion
    (completed and not discarded by the gold rule) and no open assignment of someone else; the one with
    the fewest tries first, then by id."""
    taken: dict[str, int] = {}
    closed, seen = set(), set()
    for a in assignments:
        if a.annotator_id == annotator_id:
            seen.add(a.batch_id)
        if a.completed:
            batch = next((b for b in main if b.batch_id == a.batch_id), None)
            if batch is not None and not batch_discarded(truth, batch, list(a.answers.values())):
                closed.add(a.batch_id)
        elif not a.expired(now):
            closed.add(a.batch_id)
        taken[a.batch_id] = taken.get(a.batch_id, 0) + 1
    free = [b for b in main if b.batch_id not in closed and b.batch_id not in seen]
    return min(free, key=lambda b: (taken.get(b.batch_id, 0), b.batch_id)) if free else None
