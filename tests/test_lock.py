"""The workspace lock: one writing command at a time; the second says who holds it and exits 3, or
waits with --wait; a lock of a dead process is taken over; reads need none (issue 12, item 8)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.engine.runner import run_stages, stage_status
from datagen.lock import LOCK_FILE, WorkspaceBusy, current_holder, read_holder, workspace_lock
from datagen.outcome import EXIT_BUSY
from tests.ingest_fixtures import coco_dict, write_images, write_json
from tests.workspace_fixtures import make_toy_workspace

REPO = Path(__file__).resolve().parents[1]

HOLDER = """
import sys, time
from pathlib import Path
from datagen.lock import workspace_lock
root, ready, release = sys.argv[1:4]
with workspace_lock(root, command="holder for the lock test"):
    Path(ready).write_text("1")
    while not Path(release).exists():
        time.sleep(0.02)
"""


class Holder:
    """A separate process holding the workspace lock until ``release()`` (or a kill)."""

    def __init__(self, root: Path, tmp: Path):
        self.ready, self.release_file = tmp / "ready", tmp / "release"
        self.proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(root), str(self.ready), str(self.release_file)],
                                     cwd=REPO)
        deadline = time.time() + 120
        while not self.ready.exists():
            assert self.proc.poll() is None, "the holder exited early"
            assert time.time() < deadline, "the holder never took the lock"
            time.sleep(0.02)

    def release(self) -> None:
        self.release_file.write_text("1")
        self.proc.wait(timeout=60)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=60)


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "datagen.cli", *args], capture_output=True, text=True, cwd=REPO,
                          **kw)


def test_second_writer_says_who_holds_the_lock_and_exits_3(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    holder = Holder(ws.root, tmp_path)
    try:
        p = _cli("run", "-w", str(ws.root), "--stage", "toy", "--workers", "1")
        # Before: both runs computed every shard.
        assert p.returncode == EXIT_BUSY, p.stderr
        assert f"pid {holder.proc.pid}" in p.stderr and "holder for the lock test" in p.stderr
        assert "since" in p.stderr and "--wait" in p.stderr and "Traceback" not in p.stderr
        assert not list((ws.root / "tables" / "stage_runs").glob("toy-*.parquet"))  # it ran nothing
        images = write_images(tmp_path / "images")
        ann = write_json(tmp_path / "coco.json", coco_dict())
        p = _cli("ingest", "coco", str(ann), "--images", str(images), "-w", str(ws.root))
        assert p.returncode == EXIT_BUSY and f"pid {holder.proc.pid}" in p.stderr, p.stderr
        p = _cli("priors", "import", "--builtin", "-w", str(ws.root))
        assert p.returncode == EXIT_BUSY, p.stderr
        # Reads take no lock: status answers and says who is writing; sql answers.
        p = _cli("status", "-w", str(ws.root))
        assert p.returncode == 0 and f"busy: pid {holder.proc.pid}" in p.stderr, p.stderr
        p = _cli("sql", "-w", str(ws.root), "SELECT count(*) AS n FROM images", "--json")
        assert p.returncode == 0 and json.loads(p.stdout) == [{"n": 2}], p.stderr
        # The library says the same.
        with pytest.raises(WorkspaceBusy, match=f"pid {holder.proc.pid}"):
            run_stages(ws, ["toy"], workers=1)
    finally:
        holder.release()
    assert read_holder(ws.root) is None  # emptied on release
    assert run_stages(ws, ["toy"], workers=1).ok


def test_wait_waits_for_the_holder_then_runs(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    holder = Holder(ws.root, tmp_path)
    err = tmp_path / "run.err"
    with err.open("w") as f:
        run = subprocess.Popen([sys.executable, "-m", "datagen.cli", "run", "-w", str(ws.root), "--stage", "toy",
                                "--workers", "1", "--wait"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=f)
    try:
        deadline = time.time() + 120
        while "waiting for the workspace lock" not in err.read_text():
            assert run.poll() is None, err.read_text()
            assert time.time() < deadline, "the waiting run never said it waits"
            time.sleep(0.05)
        assert f"pid {holder.proc.pid}" in err.read_text()
        assert not list((ws.root / "tables" / "stage_runs").glob("toy-*.parquet"))  # still waiting
    finally:
        holder.release()
    assert run.wait(timeout=300) == 0, err.read_text()
    assert next(r for r in stage_status(ws) if r["stage"] == "toy")["done"] == 1


def test_lock_of_a_killed_process_is_taken_over(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    holder = Holder(ws.root, tmp_path)
    pid = holder.proc.pid
    holder.kill()
    assert read_holder(ws.root).pid == pid  # the file still names the dead holder ...
    assert current_holder(ws) is None  # ... which status does not report
    p = _cli("run", "-w", str(ws.root), "--stage", "toy", "--workers", "1")
    assert p.returncode == 0, p.stderr  # ... and the lock is free: the kernel dropped it with the process
    # A lock file naming a dead pid (copied workspace, killed holder) is no lock either.
    (ws.root / LOCK_FILE).write_text(json.dumps({"pid": 2**22 + 12345, "host": os.uname().nodename,
                                                 "since": "2020-01-01T00:00:00+00:00", "command": "datagen run"}))
    with workspace_lock(ws, command="takeover"):
        assert read_holder(ws.root).pid == os.getpid() and read_holder(ws.root).command == "takeover"


def test_lock_is_reentrant_in_a_thread_and_exclusive_across_threads(tmp_path):
    import threading

    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    seen: list[str] = []
    with workspace_lock(ws, command="outer"):
        with workspace_lock(ws, command="inner"):  # export -> run_stages
            assert read_holder(ws.root).command == "outer"
        assert run_stages(ws, ["toy"], workers=1).ok  # takes it again in this thread

        def other() -> None:
            try:
                with workspace_lock(ws):
                    seen.append("got it")
            except WorkspaceBusy:
                seen.append("busy")

        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert seen == ["busy"]
