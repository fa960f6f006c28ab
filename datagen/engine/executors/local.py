"""The ``local`` executor: a process pool (``--workers``), or this process for one worker.

A stage whose backends need a GPU (``resources_for(config).gpus > 0``) runs on one worker per
visible GPU (:func:`datagen.engine.devices.visible_gpus`), each given its GPU by worker index before
anything is imported, its model loaded once; with one GPU or none, on one worker: this process.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from datagen.engine.contract import Stage
from datagen.engine.devices import assign_worker_gpu, visible_gpus
from datagen.engine.executors.base import Tracker, progress_bar
from datagen.engine.records import ShardOutcome, execute_shard, record_run
from datagen.store import Workspace

# How often a worker checks that the process that started it is still there (seconds).
PARENT_POLL_S = 0.25


def _worker_init(parent_pid: int) -> None:
    # One BLAS thread per worker: the pool already uses every core.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    threading.Thread(target=_exit_with_parent, args=(parent_pid,), name="datagen-parent-watch",
                     daemon=True).start()


def _exit_with_parent(parent_pid: int) -> None:
    """Exit this worker as soon as its parent is gone.

    A parent killed with SIGKILL (``kill -9``, the OOM killer) cannot shut its pool down: its workers
    would wait on the task queue forever (each holding a loaded model), and the resource tracker with
    them, since they keep its pipe open. An orphan is re-parented (to init or a subreaper), so a
    changed ``getppid()`` means the parent died. The shard in progress is abandoned: its part was
    being written under ``ws/tmp`` and is never renamed into place, and without a run record the
    next run redoes it.
    """
    while True:
        time.sleep(PARENT_POLL_S)
        if os.getppid() != parent_pid:
            os._exit(1)


def _gpu_worker_init(gpus, parent_pid: int) -> None:
    # Each worker takes the next GPU id (worker index order) before any model library is imported.
    assign_worker_gpu(gpus.get())
    _worker_init(parent_pid)


class LocalExecutor:
    def __init__(self, ws: Workspace, workers: int, gpus: list[str] | None = None):
        self.ws = ws
        self.gpus = gpus  # a pool of GPU workers, one per id
        self.workers = len(gpus) if gpus else (workers or os.cpu_count() or 1)
        self._pool: ProcessPoolExecutor | None = None
        self._gpu_executor: LocalExecutor | None = None

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            # spawn, not fork: the parent may hold DuckDB/BLAS threads that fork would copy mid-state.
            ctx = mp.get_context("spawn")
            init, args = _worker_init, (os.getpid(),)
            if self.gpus:
                queue = ctx.Queue()
                for g in self.gpus:
                    queue.put(g)
                init, args = _gpu_worker_init, (queue, os.getpid())
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=init, initargs=args)
        return self._pool

    def map_shards(self, stage: type[Stage], jobs: list[tuple[int, str]], overrides: list[str],
                   progress: bool = False) -> Iterator[ShardOutcome]:
        root = str(self.ws.root)
        one_worker = self.workers == 1
        if self.gpus is None and stage.resources_for(self.ws.config(overrides)).gpus > 0:
            gpus = visible_gpus()
            if len(gpus) > 1:
                if self._gpu_executor is not None and self._gpu_executor.gpus != gpus:
                    self._gpu_executor.close()
                    self._gpu_executor = None
                if self._gpu_executor is None:
                    self._gpu_executor = LocalExecutor(self.ws, len(gpus), gpus)
                yield from self._gpu_executor.map_shards(stage, jobs, overrides, progress)
                return
            one_worker = True  # one GPU, or the CPU: one worker holding the model
        if one_worker:
            with progress_bar(progress) as prog:
                tr = Tracker(prog, stage.name, len(jobs))
                for shard, key in jobs:
                    o = execute_shard(root, stage.name, shard, overrides, key)
                    tr.update(o)
                    yield o
            return
        pool = self._get_pool()
        with progress_bar(progress) as prog:
            tr = Tracker(prog, stage.name, len(jobs))
            pending = {pool.submit(execute_shard, root, stage.name, s, overrides, k): (s, k) for s, k in jobs}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    shard, key = pending.pop(fut)
                    try:
                        o = fut.result()
                    except BrokenProcessPool as e:
                        # A worker died (killed, out of memory, segfault): record, restart the pool.
                        msg = f"worker process died: {e}"
                        record_run(self.ws, stage.name, shard, "failed", key, 0, 0, 0.0, msg)
                        o = ShardOutcome(stage.name, shard, False, 0, 0, 0.0, msg)
                        self._pool = None
                    tr.update(o)
                    yield o
                if self._pool is None and pending:
                    # Resubmit what the broken pool lost to a fresh one.
                    lost = list(pending.values())
                    pending.clear()
                    pool = self._get_pool()
                    pending = {pool.submit(execute_shard, root, stage.name, s, overrides, k): (s, k) for s, k in lost}

    def close(self) -> None:
        if self._gpu_executor is not None:
            self._gpu_executor.close()
            self._gpu_executor = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
