"""Resource failures and dead parents: transient errors fail the shard (a rerun retries it), and pool
workers do not outlive a parent killed with SIGKILL (issue 12, items 4 and 5)."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.engine.runner import run_stages, stage_status
from tests.workspace_fixtures import make_toy_workspace

REPO = Path(__file__).resolve().parents[1]


def _toy_status(ws, sets):
    return next(r for r in stage_status(ws, sets) if r["stage"] == "toy")


def test_is_transient_tells_resource_failures_from_data_errors():
    from datagen.engine.contract import RowError, TransientError, error_of, is_transient

    assert is_transient(MemoryError())
    assert is_transient(OSError(errno.ENOSPC, "No space left on device"))
    assert is_transient(TimeoutError("read timed out"))
    wrapped = RuntimeError("fit failed")
    wrapped.__cause__ = MemoryError()
    assert is_transient(wrapped)
    class OutOfMemoryError(RuntimeError):  # torch.cuda.OutOfMemoryError's shape
        pass

    assert is_transient(OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"))
    assert not is_transient(ValueError("bad bbox"))
    assert not is_transient(FileNotFoundError(errno.ENOENT, "No such file"))
    assert not is_transient(RowError("too_few_points", "3 points"))
    with pytest.raises(TransientError, match="synth:1: MemoryError"):
        error_of("synth:1", MemoryError("Unable to allocate"))
    assert error_of("synth:1", ValueError("x")).kind == "ValueError"


@pytest.mark.parametrize("kind", ["memory", "disk_full", "timeout"])
def test_transient_row_failure_fails_the_shard_and_a_rerun_retries_it(tmp_path, kind):
    marker = tmp_path / "transient-armed"
    marker.write_text("1")
    ws = make_toy_workspace(tmp_path / "ws", n_images=4, anns_per_image=2, shard_size=2)
    sets = [f"toy.transient_marker='{marker}'", f"toy.transient_kind='{kind}'"]
    rep = run_stages(ws, ["toy"], sets, workers=1)
    toy = rep.stages[0]
    # Before the fix: 2 finished shards with 0 rows and 8 errors rows of kind MemoryError/OSError.
    assert not rep.ok and toy.shards_failed == 2 and toy.rows == 0
    assert all("transient failure" in f and "rerun" in f for f in toy.failures), toy.failures
    assert ws.query("SELECT count(*) AS n FROM errors WHERE stage = 'toy'").to_pylist()[0]["n"] == 0
    st = _toy_status(ws, sets)
    assert (st["failed"], st["done"]) == (2, 0)
    marker.unlink()  # the machine has memory / disk / a server again
    again = run_stages(ws, ["toy"], sets, workers=1)
    assert again.ok and again.stages[0].shards_run == 2 and again.stages[0].rows == 8
    assert _toy_status(ws, sets)["done"] == 2


def test_transient_failure_exits_1_from_the_cli(tmp_path):
    marker = tmp_path / "transient-armed"
    marker.write_text("1")
    ws = make_toy_workspace(tmp_path / "ws", n_images=2, anns_per_image=1, shard_size=2)
    cmd = [sys.executable, "-m", "datagen.cli", "run", "-w", str(ws.root), "--stage", "toy", "--workers", "1",
           "--set", f"toy.transient_marker='{marker}'"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 1, p.stderr
    assert "MemoryError" in p.stderr and "transient failure" in p.stderr


def _descendants(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (Linux /proc; children are listed per thread)."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = (task / "children").read_text().split()
            except OSError:
                continue
            for k in map(int, kids):
                if k not in out:
                    out.add(k)
                    todo.append(k)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find the pool's processes")
def test_pool_workers_and_resource_tracker_exit_when_the_parent_is_killed(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=40, anns_per_image=2, shard_size=1)
    cmd = [sys.executable, "-m", "datagen.cli", "run", "-w", str(ws.root), "--stage", "toy", "--workers", "2",
           "--set", "toy.delay_s=0.2"]
    # A session of its own, so that nothing but our kill of the parent reaches the children.
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    kids: set[int] = set()
    try:
        runs = ws.root / "tables" / "stage_runs"
        deadline = time.time() + 180
        while time.time() < deadline:
            kids = _descendants(proc.pid)
            # Two pool workers and the resource tracker, with a shard finished: the pool is busy.
            if len(kids) >= 3 and any(runs.glob("toy-*.parquet")):
                break
            time.sleep(0.05)
        assert len(kids) >= 3, f"the pool did not start: {kids}"
        os.kill(proc.pid, signal.SIGKILL)  # the parent only, as an OOM killer or `kill -9 PID` does
        proc.wait()
        deadline = time.time() + 15
        while time.time() < deadline and any(_alive(k) for k in kids):
            time.sleep(0.1)
        survivors = [k for k in kids if _alive(k)]
        # Before the fix both workers (and the tracker) lived on, reparented to init.
        assert not survivors, f"processes outlived their killed parent: {survivors}"
    finally:
        for k in kids:
            try:
                os.kill(k, signal.SIGKILL)
            except ProcessLookupError:
                pass
