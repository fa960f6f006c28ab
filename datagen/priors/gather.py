"""The `priors` stage's work: gather the size priors the filters and ``prior_fit`` use.

It copies the builtin file into ``size_priors`` (``priors.builtin``) and, only with
``priors.backend = "llm"``, asks the LLM about categories that lack one. User files come in
through ``datagen priors import`` and estimates through ``datagen priors estimate``; both change
the parts of ``size_priors``, which the engine fingerprints for table stages, so the next run
redoes ``sizes``.
"""

from __future__ import annotations

from datagen.config import Config
from datagen.engine.contract import TableOutcome
from datagen.priors.config import PriorsConfig
from datagen.priors.estimate import estimate_priors, vocabulary
from datagen.priors.table import PART_OF_ORIGIN, effective_priors, load_builtin_priors, priors_digest
from datagen.store import Workspace
from datagen.vlm.calls import offline_mode
from schemas import PriorOrigin


def gather_priors(ws: Workspace, config: Config) -> TableOutcome:
    """Refresh the builtin copy, ask the LLM when configured; count priors per origin."""
    cfg: PriorsConfig = config["priors"]  # type: ignore[assignment]
    if cfg.builtin:
        load_builtin_priors(ws, config)
    else:
        ws.remove_parts("size_priors", PART_OF_ORIGIN[PriorOrigin.builtin])
    lines: list[str] = []
    errors = 0
    if cfg.backend == "llm":
        # New LLM priors under an unchanged key (e.g. `run --force priors`) must still redo `sizes`.
        report = estimate_priors(ws, config, offline=cfg.offline or offline_mode(), progress=False)
        errors = len(report.failed)
        lines += report.lines
        if report.breaker:
            # The endpoint is down: fail the stage (exit 1, a rerun asks again) rather than finish it
            # with every category's prior missing. What was answered is stored and cached already.
            raise RuntimeError(f"LLM endpoint unreachable: {report.not_sent} of {len(report.requested)} prior "
                               f"requests not sent, the circuit breaker opened after {report.breaker}; check "
                               "[llm] base_url and rerun")
    eff = effective_priors(ws, config)
    vocab = {c.category_id for c in vocabulary(ws)}
    by_cat = dict(zip(eff["category_id"].to_pylist(), eff["origin"].to_pylist(), strict=True))
    origins = {str(o): 0 for o in PriorOrigin}
    for cid in vocab:
        if cid in by_cat:
            origins[str(by_cat[cid])] += 1
    missing = sorted(vocab - set(by_cat))
    lines.insert(0, f"{len(vocab)} categories: " + ", ".join(f"{k} {v}" for k, v in origins.items())
                 + f", no prior {len(missing)}")
    summary = {"categories": len(vocab), "by_origin": origins, "without_prior": len(missing),
               "no_prior_categories": missing[:50], "priors_digest": priors_digest(eff), "lines": lines}
    return TableOutcome(rows=eff.num_rows, errors=errors, summary=summary)
