"""Candidate generator ``prior_fit`` for stage ``candidates``: boxes extended to the size prior.

Importing this module registers the generator (``stages.candidates.register_generator``); list
it in ``candidates.generators`` to run it. Its parameters are ``candidates.prior_fit``
(:class:`datagen.lifting.prior_fit_config.PriorFitConfig`).

The generator needs the category's size prior (``datagen.priors.effective_priors``: user > llm >
builtin). :func:`load_priors` reads them once per worker process and workspace; the candidates
stage's setup calls it (the ``setup`` hook of ``register_generator``). Objects of a category with
no prior get no ``prior_fit`` candidate: the generator returns None.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datagen.config import Config
from datagen.lifting.object_points import ObjectPoints
from datagen.lifting.prior_fit import fit_prior_box
from datagen.lifting.ransac_pca import FitResult
from datagen.store import Workspace
from stages.candidates import CandidatesConfig, ObjectItem, register_generator

# Priors (category_id -> prior row as a dict) per workspace root, and the root in use. Worker
# processes are per run, so the cache never outlives a change of the priors table within a run.
_PRIORS: dict[str, dict[str, dict[str, Any]]] = {}
_ACTIVE: list[str] = []


def load_priors(ws: Workspace, config: Config) -> None:
    """Read the workspace's effective size priors into this process's cache and make them active."""
    from datagen.priors import effective_priors

    root = str(ws.root)
    if root not in _PRIORS:
        _PRIORS[root] = {r["category_id"]: r for r in effective_priors(ws, config).to_pylist()}
    _ACTIVE[:] = [root]


def set_priors(priors: dict[str, dict[str, Any]], key: str = "<given>") -> None:
    """Use these priors (category_id -> dict with shortest_min ... longest_max) in this process."""
    _PRIORS[key] = dict(priors)
    _ACTIVE[:] = [key]


def active_priors() -> dict[str, dict[str, Any]]:
    """The priors the generator uses now (category_id -> prior dict)."""
    if not _ACTIVE:
        raise RuntimeError("prior_fit: no size priors loaded (stages.prior_fit.load_priors was not called)")
    return _PRIORS[_ACTIVE[0]]


def gen_prior_fit(item: ObjectItem, pts: ObjectPoints, cfg: CandidatesConfig,
                  rng: np.random.Generator) -> FitResult | None:
    """The ``prior_fit`` candidate of one object, or None when its category has no size prior."""
    prior = active_priors().get(item.obj["category_id"])
    if prior is None:
        return None
    ctx = item.ctx
    return fit_prior_box(pts, ctx.gravity, prior, ctx.K, ctx.boxes[item.obj["annotation_id"]], cfg.prior_fit, rng,
                         floor=ctx.floor, depth_m=ctx.depth_m)


register_generator("prior_fit", gen_prior_fit, setup=load_priors)
