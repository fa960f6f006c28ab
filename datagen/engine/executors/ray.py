"""The ``ray`` executor: shards as Ray tasks; stages that need GPUs run in an actor pool.

A stage whose backends need a GPU (``resources_for(config).gpus > 0``) runs as a pool of actors, one
per ``gpus`` GPUs of the cluster (Ray gives each its GPU through ``CUDA_VISIBLE_DEVICES``), each
holding the stage set up once (its model loaded once, recorded in ``backend_loads``) and taking one
shard after another; each shard goes through its backends in batches of their ``batch_size``. A
cluster without GPUs gets one actor on the CPU. An actor that dies fails the shard it held; a fresh
actor takes its place for the remaining shards.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

from datagen.engine.contract import Resources, Stage
from datagen.engine.executors.base import Tracker, progress_bar
from datagen.engine.records import ShardOutcome, execute_shard, record_run
from datagen.store import Workspace


class RayExecutor:
    """Shards as Ray tasks; stages that need GPUs run in an actor pool, one model per actor."""

    def __init__(self, ws: Workspace, workers: int, address: str):
        import ray

        self.ws = ws
        self._ray = ray
        if not ray.is_initialized():
            kwargs = {"address": address} if address else {"num_cpus": workers or os.cpu_count()}
            ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False, **kwargs)

    def _failed(self, stage: str, shard: int, key: str, e: Exception, what: str) -> ShardOutcome:
        msg = f"{what}: {type(e).__name__}: {e}"[:2000]
        record_run(self.ws, stage, shard, "failed", key, 0, 0, 0.0, msg)
        return ShardOutcome(stage, shard, False, 0, 0, 0.0, msg)

    def map_shards(self, stage: type[Stage], jobs: list[tuple[int, str]], overrides: list[str],
                   progress: bool = False) -> Iterator[ShardOutcome]:
        ray = self._ray
        root = str(self.ws.root)
        res = stage.resources_for(self.ws.config(overrides))
        with progress_bar(progress) as prog:
            tr = Tracker(prog, stage.name, len(jobs))
            if res.gpus > 0:
                for o in self._actor_pool(stage, res, jobs, overrides):
                    tr.update(o)
                    yield o
                return
            remote = ray.remote(num_cpus=res.cpus)(execute_shard)
            refs = {remote.remote(root, stage.name, s, overrides, k): (s, k) for s, k in jobs}
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1)
                for ref in ready:
                    shard, key = refs.pop(ref)
                    try:
                        o = ray.get(ref)
                    except Exception as e:  # noqa: BLE001 - a lost worker fails its shard only
                        o = self._failed(stage.name, shard, key, e, "ray task failed")
                    tr.update(o)
                    yield o

    def actor_count(self, res: Resources, n_jobs: int) -> tuple[int, float]:
        """(actors, GPUs per actor) for a stage needing ``res``: one actor per ``res.gpus`` GPUs of the
        cluster, at most one per shard; one CPU actor (0 GPUs) on a cluster without enough GPUs."""
        n_gpus = float(self._ray.cluster_resources().get("GPU", 0))
        if n_gpus >= res.gpus:
            return max(1, min(int(n_gpus // res.gpus), n_jobs)), res.gpus
        return 1, 0.0

    def _actor_pool(self, stage: type[Stage], res: Resources, jobs: list[tuple[int, str]],
                    overrides: list[str]) -> Iterator[ShardOutcome]:
        ray = self._ray
        root = str(self.ws.root)
        n_actors, gpus = self.actor_count(res, len(jobs))
        actor_cls = ray.remote(num_cpus=res.cpus, num_gpus=gpus)(_ShardActor)
        actors = [actor_cls.remote() for _ in range(n_actors)]
        todo = list(jobs)
        inflight: dict[Any, tuple[Any, int, str]] = {}

        def submit(actor: Any) -> None:
            shard, key = todo.pop(0)
            inflight[actor.run.remote(root, stage.name, shard, overrides, key)] = (actor, shard, key)

        try:
            for a in actors:
                if todo:
                    submit(a)
            while inflight:
                ready, _ = ray.wait(list(inflight), num_returns=1)
                for ref in ready:
                    actor, shard, key = inflight.pop(ref)
                    try:
                        o = ray.get(ref)
                    except Exception as e:  # noqa: BLE001 - a dead actor fails its shard; a fresh one goes on
                        o = self._failed(stage.name, shard, key, e, "ray actor failed")
                        ray.kill(actor, no_restart=True)
                        actors.remove(actor)
                        actor = actor_cls.remote()
                        actors.append(actor)
                    yield o
                    if todo:
                        submit(actor)
        finally:
            for a in actors:
                ray.kill(a, no_restart=True)

    def close(self) -> None:
        pass


class _ShardActor:
    """Holds a stage's loaded model across shards (``execute_shard`` caches the stage per process)."""

    def run(self, root: str, stage_name: str, shard: int, overrides: list[str], key: str) -> ShardOutcome:
        return execute_shard(root, stage_name, shard, overrides, key)
