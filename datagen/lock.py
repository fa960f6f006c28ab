"""The workspace lock: one writing command at a time per workspace.

Everything that writes tables takes it: ``run`` (and ``filter``), ``ingest``, ``export`` and ``sample``
(they run missing stages first), ``priors estimate`` / ``import`` and ``verify --repair``; in the
library, :func:`datagen.engine.runner.run_stages`, the ingest transaction and
:func:`datagen.integrity.repair` take it too. Reads (``status``, ``sql``, ``show``, ``stats``) take
none. A second writer is refused with :class:`WorkspaceBusy`, which names the holder (pid, since,
command); ``wait=True`` (``--wait``) waits for it instead.

It is an advisory ``flock`` on ``ws/datagen.lock``: the kernel releases it when its holder exits,
however it exits (``kill -9`` included), so a lock left by a dead process is taken over at once. The
file's content (pid, host, since, command; emptied on release) only describes the holder for
messages and ``status``. The lock is re-entrant within a thread (``export`` holds it and runs stages
that take it again); other threads of the same process queue like other processes. Pool and Ray
workers of a run write under their parent's lock. The annotation app (a later issue) writes only
its own tables (judgements), which no stage writes, so it needs no lock for them; anything of it
that writes engine tables must take this lock briefly.
"""

from __future__ import annotations

import datetime as dt
import fcntl
import json
import os
import socket
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from datagen.store import Workspace, WorkspaceError

LOCK_FILE = "datagen.lock"


@dataclass(frozen=True)
class LockHolder:
    """Who holds (or last held) a workspace lock, as its lock file says."""

    pid: int | None
    host: str
    since: str
    command: str

    def describe(self) -> str:
        who = f"pid {self.pid}" if self.pid else "another process (not yet recorded)"
        if self.host and self.host != socket.gethostname():
            who += f" on {self.host}"
        since = f" since {self.since}" if self.since else ""
        cmd = f" running `{self.command}`" if self.command else ""
        return f"{who}{cmd}{since}"


class WorkspaceBusy(WorkspaceError):
    """Another process holds the workspace lock (the CLI exits 3, ``datagen.outcome.EXIT_BUSY``)."""

    def __init__(self, root: Path, holder: LockHolder):
        self.root = root
        self.holder = holder
        super().__init__(f"workspace {root} is busy: {holder.describe()} holds its lock; wait for it to finish "
                         "or pass --wait to wait for it")


def _root(ws: Workspace | Path | str) -> Path:
    return ws.root if isinstance(ws, Workspace) else Path(ws).resolve()


def read_holder(root: Path) -> LockHolder | None:
    """The holder the lock file names, or None when it is empty or unreadable (no lock is taken)."""
    try:
        text = (root / LOCK_FILE).read_text()
    except OSError:
        return None
    if not text.strip():
        return None
    try:
        d = json.loads(text)
        return LockHolder(int(d["pid"]) if d.get("pid") else None, str(d.get("host", "")), str(d.get("since", "")),
                          str(d.get("command", "")))
    except (ValueError, TypeError, KeyError):
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def current_holder(ws: Workspace | Path | str) -> LockHolder | None:
    """The live process that seems to hold the lock (for ``status``), without touching the lock:
    the lock file's holder when its pid is alive on this host. Display only; never a decision."""
    holder = read_holder(_root(ws))
    if holder is None or holder.pid is None:
        return None
    if holder.host == socket.gethostname() and not _pid_alive(holder.pid):
        return None  # left by a killed process: the flock is already free
    return holder


_local = threading.local()


def _held() -> dict[Path, list[int]]:
    """This thread's locks: root -> [fd, depth]."""
    if not hasattr(_local, "held"):
        _local.held = {}
    return _local.held


def default_command() -> str:
    """This process's command line, as a person would type it (``datagen run -w ws --all``)."""
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path("python")
    prog = "datagen" if argv0.name == "datagen" or (argv0.name == "cli.py" and argv0.parent.name == "datagen") \
        else argv0.name
    return " ".join([prog, *sys.argv[1:]])[:300]


@contextmanager
def workspace_lock(ws: Workspace | Path | str, command: str | None = None, wait: bool = False,
                   on_wait: Callable[[LockHolder | None], None] | None = None) -> Iterator[None]:
    """Hold the workspace's lock for the block.

    ``command`` describes this holder to others (default: this process's command line). When another
    process holds the lock: raise :class:`WorkspaceBusy` naming it, or with ``wait`` call ``on_wait``
    once with the holder and block until it is free.
    """
    root = _root(ws)
    held = _held()
    if root in held:  # re-entrant: export -> run_stages, ingest CLI -> ingest transaction
        held[root][1] += 1
        try:
            yield
        finally:
            held[root][1] -= 1
        return
    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = read_holder(root) or LockHolder(None, "", "", "")
            if not wait:
                raise WorkspaceBusy(root, holder) from None
            if on_wait is not None:
                on_wait(holder)
            fcntl.flock(fd, fcntl.LOCK_EX)
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "since": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                "command": command or default_command()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        held[root] = [fd, 1]
        try:
            yield
        finally:
            del held[root]
            os.ftruncate(fd, 0)  # nobody holds it now; the flock itself goes with close()
    finally:
        os.close(fd)
