"""Rows of the model-load records: which worker loaded which backend, for which shard's run."""

from __future__ import annotations

from pydantic import Field

from schemas.base import Row


class BackendLoadRow(Row):
    """One load of a model backend (its ``setup()``) by a worker, recorded with the shard whose run did it.

    A shard's loads part is rewritten when the shard reruns, so the table holds the loads behind the
    current shard records: under ``--executor ray`` one per actor, locally one per worker."""

    table_name = "backend_loads"
    primary_key = ("stage", "shard", "backend", "worker")

    stage: str
    shard: int
    backend: str = Field(description="<kind>.<name>")
    worker: str = Field(description="host:pid of the process that loaded it")
    device: str = Field(description="where it runs: cpu, cuda, cuda:N, vulkan:N")
    seconds: float = Field(description="the stage's setup time in that worker (every backend it loads)")
