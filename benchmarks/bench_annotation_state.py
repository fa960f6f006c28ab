"""What one ``/start`` costs the annotation app's event loop late in a large study: ``next_batch`` on the
library's HumanState against the app's LiveState (reviews memoized), with the same answer.

    .venv/bin/python benchmarks/bench_annotation_state.py --batches 1000 --tasks 55 --done 0.9

Writes ``--batches`` main batches of ``--tasks`` tasks (5 gold) to a temporary workspace (rows only, no
images), then completes ``--done`` of them in memory, one annotator each, and times ``next_batch`` for a
new annotator: on HumanState, on LiveState the first time (every review computed once) and after one
more judgement (what a /start between submits costs).
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from annotation_ui.live_state import LiveState  # noqa: E402
from datagen.human import append_rows, read_state  # noqa: E402
from datagen.store import Workspace  # noqa: E402
from schemas.human import TaskBatchRow, TaskRow  # noqa: E402

NOW = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)


def _study(ws: Workspace, n_batches: int, n_tasks: int) -> None:
    tasks, batches = [], []
    for b in range(n_batches):
        bid = f"main-{b:05d}"
        for i in range(n_tasks):
            tasks.append(TaskRow(task_id=f"{bid}:t{i:03d}", batch_id=bid, position=i,
                                 role="gold" if i < 5 else "regular", split="val", image_id="img",
                                 annotation_id=f"ann-{b}-{i}", category_id="chair", box_xyxy=[0, 0, 1, 1],
                                 candidates=[{"letter": c, "candidate_id": f"c-{b}-{i}-{c}", "generator": "g",
                                              "crop_png": "x.png", "view_pngs": []} for c in "ABC"],
                                 answer_letter=None, overlay_png="x.png", seed=0, created_at=NOW))
        batches.append(TaskBatchRow(batch_id=bid, kind="main", split="val", position=b, n_tasks=n_tasks, n_gold=5,
                                    manifest="m.json", tasks_dir="tasks", seed=0, created_at=NOW))
    append_rows(ws, "tasks", tasks, writer="build")
    append_rows(ws, "task_batches", batches, writer="build")


def _complete(state, n_done: int, n_tasks: int) -> None:
    for b in range(n_done):
        aid, bid = f"a{b}", f"main-{b:05d}"
        state.add_assignment({"assignment_id": aid, "batch_id": bid, "annotator_id": f"p{b}", "state": "completed",
                              "token_hash": "h", "created_at": NOW, "updated_at": NOW, "expires_at": None,
                              "external_ids": {}})
        for i in range(n_tasks):
            state.add_judgement({"judgement_id": f"j{b}-{i}", "assignment_id": aid, "task_id": f"{bid}:t{i:03d}",
                                 "annotator_id": f"p{b}", "choice": None, "quality": "unacceptable_3d",
                                 "submitted_at": NOW})


def _timed(f):
    t0 = time.perf_counter()
    out = f()
    return out, 1000 * (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, default=1000)
    ap.add_argument("--tasks", type=int, default=55, help="tasks per batch (the paper: 50 + 5 gold)")
    ap.add_argument("--done", type=float, default=0.9, help="share of the batches completed")
    args = ap.parse_args()
    n_done = int(args.batches * args.done)
    with tempfile.TemporaryDirectory() as d:
        ws = Workspace.init(Path(d) / "ws")
        _study(ws, args.batches, args.tasks)
        plain, live = read_state(ws), LiveState.of(read_state(ws))
    for s in (plain, live):
        _complete(s, n_done, args.tasks)
    a, ms_plain = _timed(lambda: plain.next_batch("new", NOW))
    b, ms_first = _timed(lambda: live.next_batch("new", NOW))
    open_b = f"main-{n_done:05d}"
    for s in (plain, live):  # one more answer, as between two /start calls
        s.add_assignment({"assignment_id": "open", "batch_id": open_b, "annotator_id": "busy", "state": "active",
                          "token_hash": "h2", "created_at": NOW, "updated_at": NOW, "expires_at": None,
                          "external_ids": {}})
        s.add_judgement({"judgement_id": "j-open", "assignment_id": "open", "task_id": f"{open_b}:t000",
                         "annotator_id": "busy", "choice": "A", "quality": "good_fit", "submitted_at": NOW})
    c, ms_after = _timed(lambda: live.next_batch("new", NOW))
    d_, ms_plain2 = _timed(lambda: plain.next_batch("new", NOW))
    assert a == b and c == d_, (a, b, c, d_)
    print(f"{args.batches} batches of {args.tasks} tasks, {n_done} completed ({n_done * args.tasks} judgements): "
          f"next_batch HumanState {ms_plain:.0f} ms (again after one answer {ms_plain2:.0f} ms); LiveState first "
          f"{ms_first:.0f} ms, after one answer {ms_after:.1f} ms; same answers ({c.batch_id})")


if __name__ == "__main__":
    main()
