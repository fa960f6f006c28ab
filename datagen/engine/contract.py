"""The stage contract: what a stage declares, the registry, and the stage graph derived from it.

A *shard stage* turns the rows of one shard (a fixed set of images) into output rows, one work
group at a time (an image and its objects, or one row); a *table stage* works on whole tables at
once (SQL or numpy). Both declare their input tables (or views) and output row models; the stage
graph (:mod:`datagen.engine.graph`) is derived from those declarations. ``after`` only adds
ordering that no table carries.

Stages are found through the ``datagen.stages`` entry points (:mod:`datagen.plugins`); this package
never imports ``stages`` by name.
"""

from __future__ import annotations

import errno
import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import BaseModel

from datagen.config import Config
from schemas import Row

if TYPE_CHECKING:
    from datagen.store import Workspace

STAGES: dict[str, type[Stage]] = {}
TABLE_SHARD = -1


def register_stage(cls: type[Stage]) -> type[Stage]:
    existing = STAGES.get(cls.name)
    if existing is not None and existing.__qualname__ != cls.__qualname__:
        raise ValueError(f"stage {cls.name!r} registered twice")
    STAGES[cls.name] = cls
    return cls


def get_stage(name: str) -> type[Stage]:
    try:
        return STAGES[name]
    except KeyError:
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(sorted(STAGES))}") from None


class RowError(Exception):
    """An expected per-row failure (bad input, nothing to fit): recorded with its kind, not a crash."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Resources:
    """What one worker needs: CPU cores, GPUs (a stage with gpus >= 1 runs one worker per GPU, its
    model loaded once per worker), memory in GB."""

    cpus: float = 1.0
    gpus: float = 0.0
    memory_gb: float = 0.0

    @staticmethod
    def union(items: Iterable[Resources]) -> Resources:
        """What a worker running all of ``items`` at once needs: the most of each (one model at a time)."""
        items = list(items)
        if not items:
            return Resources()
        return Resources(max(r.cpus for r in items), max(r.gpus for r in items), max(r.memory_gb for r in items))


@dataclass(frozen=True)
class ItemError:
    """A failed work item inside a group: its key (names it in ``errors``), kind and message."""

    key: str
    kind: str
    message: str


@dataclass
class GroupOutput:
    """What one work group produced: rows of the stage's output models, and its failed items."""

    rows: list[Row] = field(default_factory=list)
    errors: list[ItemError] = field(default_factory=list)


# OSError numbers that say "the machine ran short" (space, memory, file handles, time), not "this row is bad".
TRANSIENT_ERRNOS = frozenset(
    n for n in (getattr(errno, name, None) for name in (
        "ENOSPC", "EDQUOT", "ENOMEM", "EMFILE", "ENFILE", "EAGAIN", "ETIMEDOUT", "ENOBUFS",
    )) if n is not None
)


_TRANSIENT_NAMES = frozenset({"TimeoutException", "Timeout", "GetTimeoutError", "TimeoutExpired", "OutOfMemoryError"})


def is_transient(e: BaseException) -> bool:
    """Whether ``e`` is a resource failure (out of memory, disk full, a timeout) rather than bad data.

    A transient failure says nothing about the row being processed: it must fail the shard (so a
    rerun retries it), never become an ``errors`` row of a finished shard. A :class:`RowError` is
    always a data error; otherwise the exception and its explicit causes (``raise X from e``) are
    checked, so a stage that wraps a MemoryError still fails its shard.
    """
    seen: BaseException | None = e
    for _ in range(8):  # a cause chain is short; the bound guards against cycles
        if seen is None or isinstance(seen, RowError):
            return False
        if isinstance(seen, MemoryError | TimeoutError):
            return True
        if isinstance(seen, OSError) and seen.errno in TRANSIENT_ERRNOS:
            return True
        # Client libraries' timeouts (httpx, requests, ray, subprocess) and torch's CUDA out-of-memory
        # (a RuntimeError) do not derive from the builtins; match them by name rather than import
        # every library here.
        if any(c.__name__ in _TRANSIENT_NAMES for c in type(seen).__mro__):
            return True
        seen = seen.__cause__
    return False


class TransientError(RuntimeError):
    """A work item hit a resource failure (see :func:`is_transient`): its shard fails and is retried."""


def error_of(key: str, e: Exception) -> ItemError:
    """The ``errors`` entry of an exception raised while processing item ``key``.

    Raises :class:`TransientError` (from ``e``) for a resource failure: that is no property of the
    item, so it must fail the shard instead of being recorded as the item's error.
    """
    if is_transient(e):
        raise TransientError(f"{key}: {type(e).__name__}: {e}") from e
    if isinstance(e, RowError):
        return ItemError(key, e.kind, str(e))
    return ItemError(key, type(e).__name__, f"{type(e).__name__}: {e}"[:2000])


class Stage:
    """Common declaration of shard and table stages."""

    name: ClassVar[str]
    version: ClassVar[int] = 1
    kind: ClassVar[str] = "shard"
    inputs: ClassVar[tuple[str, ...]] = ()
    after: ClassVar[tuple[str, ...]] = ()  # ordering beyond the tables read (rarely needed)
    outputs: ClassVar[tuple[type[Row], ...]] = ()
    config_section: ClassVar[str | None] = None
    reads_config: ClassVar[tuple[str, ...]] = ()  # other sections it reads: part of its key, so they make it stale
    resources: ClassVar[Resources] = Resources()

    def section(self, config: Config) -> BaseModel | None:
        return config[self.config_section] if self.config_section else None

    @classmethod
    def resources_for(cls, config: Config) -> Resources:
        """What one worker of this stage needs under ``config``: a stage whose backends are chosen in
        its config answers with theirs (a GPU model makes it a GPU stage); default ``resources``."""
        return cls.resources


class ShardStage(Stage):
    """``ws`` is set by the engine before ``setup``: stages write artifacts through it.

    A stage processes work groups: ``groups`` splits a shard's inputs into (key, group) pairs and
    ``process_group`` turns one group into a :class:`GroupOutput`. A stage whose items are
    independent implements ``items`` / ``process`` instead (each item is its own group); one whose
    items share work (an image's depth map, a GPU batch) implements the group pair.
    """

    kind = "shard"
    ws: Workspace
    # Set by ``setup``: what the stage run should say once (e.g. a listed backend that was skipped);
    # recorded in each shard's ``stage_runs.message`` and shown once by the runner's report.
    warnings: list[str] = []

    def setup(self, config: Config) -> None:
        """Run once per worker before any shard (load a model)."""

    def backends_in_use(self) -> list[Any]:
        """The backends ``setup`` set up (:class:`datagen.models.base.Backend`): the engine records the
        loads of those that hold a model (table ``backend_loads``)."""
        return []

    def groups(self, inputs: dict[str, Any], config: Config) -> Iterable[tuple[str, Any]]:
        """Split a shard's input tables into work groups: (key, group). Default: one group per item."""
        return self.items(inputs, config)

    def process_group(self, group: Any, config: Config) -> GroupOutput:
        """One work group -> rows and per-item errors. Raise RowError to fail the whole group."""
        return GroupOutput(self.process(group, config))

    def items(self, inputs: dict[str, Any], config: Config) -> Iterable[tuple[str, Any]]:
        """Split a shard's input tables into work items: (key, item). The key names the item in errors."""
        raise NotImplementedError

    def process(self, item: Any, config: Config) -> list[Row]:
        """One work item -> output rows. Raise RowError for an expected failure."""
        raise NotImplementedError


class TableStage(Stage):
    kind = "table"

    def run(self, ws: Workspace, config: Config) -> TableOutcome:
        """Read whole tables, write this stage's parts, return counts."""
        raise NotImplementedError


@dataclass
class TableOutcome:
    """What a table stage did. ``message`` is recorded with its run (``stage_runs.message``), e.g.
    ``skipped: no VLM configured ...`` for a stage with nothing to call."""

    rows: int
    errors: int = 0
    summary: dict[str, Any] = field(default_factory=dict)
    message: str | None = None


# -- seeding ---------------------------------------------------------------------------------------
def rng_for(seed: int, key: str) -> np.random.Generator:
    """A generator seeded from (config seed, row id): the same draws under any executor or shard order."""
    digest = hashlib.blake2b(f"{seed}:{key}".encode(), digest_size=8).digest()
    return np.random.default_rng(int.from_bytes(digest, "little"))
