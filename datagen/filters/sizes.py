"""The paper's three size filters (stage `sizes`, `datagen filter --sizes`) and the priors they use.

The `priors` stage gathers the size priors the filters use: it copies the builtin file into ``size_priors``
(``priors.builtin``) and, only with ``priors.backend = "llm"``, asks the LLM about categories that
lack one. User files come in through ``datagen priors import`` (``datagen.priors.import_priors``) and
estimates through ``datagen priors estimate``; both change the parts of ``size_priors``, which the
engine fingerprints for table stages, so the next run redoes ``sizes``.

`sizes` runs three passes over the whole candidates table at once, in one DuckDB query streamed
to a Parquet part (nothing is held in Python), against the effective prior of each candidate's
category (user > llm > builtin; the builtin file is read directly, so it applies even before
``priors`` has run). Box axes are the sorted dimensions ``s <= m <= l``.

- ``size_absolute``: each checked axis x must lie in ``[min / t, max * t]`` of its range. The
  value is the worst axis's deviation factor ``max(x / max, min / x)`` (<= 1 inside the range) and
  the candidate passes when it is <= t. t = 1.5 for fixed-size categories and 3.0 for variable-size
  ones, 2.5 / 5.0 for fine-grained sources (``sizes.fine_grained_sources``, the candidate's
  ``annotations.source``). Flat categories skip the shortest axis; elongated ones skip the
  shortest and the longest.
- ``size_depth_width``: the box's extent along camera Z over its extent along camera X (from its 8
  corners: ``|R| @ (L, H, W)``) must be <= the category's ``max_depth_width_ratio``; catches boxes
  stretched along the viewing ray by bad depth.
- ``size_proportion``: non-flat, non-elongated categories only: ``s / m`` must be >=
  ``sizes.min_axis_proportion`` (default 0.05: a box twenty times thinner than its middle axis is
  a sheet, which a non-flat category's object is not).

Every checked candidate gets one ``filter_results`` row per applicable pass (stage ``sizes``, part
``sizes-table.parquet``) with the value, the bound and, when it fails, a reason. Candidates whose
category has no prior get no rows (they are kept, and counted in the summary). Nothing is deleted;
``annotation_status`` derives ignore3D from all filter results.
"""

from __future__ import annotations

import time
from typing import Literal

import pyarrow.compute as pc
from pydantic import Field, model_validator

from datagen.config import Config, MemorySize, Section, check_order
from datagen.engine.contract import TableOutcome
from datagen.models.registry import GeneratorNames
from datagen.priors import effective_priors, priors_digest
from datagen.sqltext import sql_list
from datagen.store import Workspace

PART = "sizes-table.parquet"
FILTERS = ("size_absolute", "size_depth_width", "size_proportion")


class SizesConfig(Section):
    """Size filters against per-category priors (paper defaults)."""

    table: Literal["final_candidates", "candidates_rotated", "candidates_translated", "candidates_raw"] = Field(
        "final_candidates",
        description="candidates table checked; candidate ids are shared across steps, so results apply to the id",
    )
    generators: GeneratorNames = Field([], description="generators checked; empty = every generator in the table")
    fixed_tolerance: float = Field(1.5, gt=1.0, description="axis tolerance factor of fixed-size categories")
    variable_tolerance: float = Field(3.0, gt=1.0, description="axis tolerance factor of variable-size categories")
    fine_grained_fixed_tolerance: float = Field(2.5, gt=1.0, description="fixed-size tolerance, fine-grained sources")
    fine_grained_variable_tolerance: float = Field(
        5.0, gt=1.0, description="variable-size tolerance, fine-grained sources"
    )
    fine_grained_sources: list[str] = Field(
        ["v3det"], description="sources (annotations.source) whose fine-grained categories get the wider tolerances"
    )
    min_axis_proportion: float = Field(
        0.05, ge=0.0, lt=1.0, description="shortest/middle axis must be >= this (non-flat, non-elongated categories)"
    )
    memory_limit: MemorySize = Field("2GB", description="DuckDB memory limit of the filter query (spills to ws/tmp)")
    threads: int = Field(0, ge=0, le=1024, description="DuckDB threads; 0 = all cores")

    @model_validator(mode="after")
    def _ordered(self) -> SizesConfig:
        # Variable-size categories get the wider tolerance: that is what tells them apart.
        check_order(self, "fixed_tolerance", "variable_tolerance")
        check_order(self, "fine_grained_fixed_tolerance", "fine_grained_variable_tolerance")
        return self



def _dev(x: str, lo: str, hi: str) -> str:
    """SQL of the deviation factor of length x from range [lo, hi]: <= 1 inside, > 1 outside."""
    return f"greatest({x} / {hi}, {lo} / greatest({x}, 1e-12))"


def _pick(axis: str, which: str) -> str:
    """SQL of the worst axis's ``min`` or ``max`` bound (axis names a column holding shortest|middle|longest)."""
    return (f"CASE {axis} WHEN 'shortest' THEN shortest_{which} WHEN 'middle' THEN middle_{which} "
            f"ELSE longest_{which} END")


def size_filters_sql(cfg: SizesConfig, priors: str = "_priors") -> str:
    """The query producing the ``filter_results`` rows of all three passes (FilterResultRow columns).

    ``priors`` names a relation with one effective prior per category_id. The shape is chosen for
    20M-row tables: box dimensions and rotations are reduced to five scalars while scanning (so
    the joins carry no nested lists), per-category bounds and tolerances are formatted once in the
    small priors relation, each annotation's prior is looked up once (one join per candidate), and
    each candidate's rows come from unnesting its list of pass numbers ([0, 1] or [0, 1, 2]: cheaper than unnesting a
    list of structs, and unlike a cross join with a join condition, which DuckDB runs as a blockwise
    nested-loop join, it keeps both threads busy: ~30% less wall time at 5M candidates); reasons are
    formatted for failures only.
    """
    gen_filter = f"WHERE list_contains({sql_list(cfg.generators)}, generator)" if cfg.generators else ""
    fine = sql_list([s.lower() for s in cfg.fine_grained_sources])
    pmin = f"{float(cfg.min_axis_proportion)!r}::DOUBLE"
    bound_prop = f">= {cfg.min_axis_proportion:g}"  # Python's %g is C's, as DuckDB's printf
    return f"""
WITH p AS (
  SELECT row_number() OVER () AS pid, *,
         CASE WHEN size_class = 'fixed' THEN {cfg.fixed_tolerance} ELSE {cfg.variable_tolerance} END::DOUBLE AS tol_n,
         CASE WHEN size_class = 'fixed' THEN {cfg.fine_grained_fixed_tolerance}
              ELSE {cfg.fine_grained_variable_tolerance} END::DOUBLE AS tol_f,
         printf('<= %g', max_depth_width_ratio) AS bound_dw
  FROM {priors}
),
pb AS (
  SELECT *, printf('<= %g', tol_n) AS bound_n, printf('<= %g', tol_f) AS bound_f FROM p
),
-- Each annotation with its whole prior, MATERIALIZED (4M rows at 20M candidates), so every candidate
-- takes one hash join; left inline, the optimizer joined every candidate with the priors twice more
-- (by category_id, then by pid), ~25% of the query.
ap AS MATERIALIZED (
  SELECT a.annotation_id, pb.*, list_contains({fine}, lower(CAST(a.source AS VARCHAR))) AS fine
  FROM annotations a JOIN pb USING (category_id)
),
c AS (
  SELECT candidate_id, annotation_id, image_id,
         least(d1, d2, d3) AS s_ax, greatest(d1, d2, d3) AS l_ax,
         d1 + d2 + d3 - least(d1, d2, d3) - greatest(d1, d2, d3) AS m_ax,
         -- camera-axis extents of the 8 corners: local (x, y, z) span (L, H, W) = (d3, d2, d1)
         abs(rz[1]) * d3 + abs(rz[2]) * d2 + abs(rz[3]) * d1 AS ext_z,
         abs(rx[1]) * d3 + abs(rx[2]) * d2 + abs(rx[3]) * d1 AS ext_x
  FROM (SELECT candidate_id, annotation_id, image_id, dimensions[1] AS d1, dimensions[2] AS d2,
               dimensions[3] AS d3, R_cam[1] AS rx, R_cam[3] AS rz
        FROM {cfg.table} {gen_filter})
),
g AS (
  SELECT c.candidate_id, c.annotation_id, c.image_id, c.s_ax, c.m_ax, c.l_ax, c.ext_z, c.ext_x, p.fine,
         p.category_id, p.shortest_min, p.shortest_max, p.middle_min, p.middle_max, p.longest_min, p.longest_max,
         p.is_flat, p.is_elongated, p.max_depth_width_ratio, p.size_class, p.bound_dw,
         CASE WHEN p.fine THEN p.tol_f ELSE p.tol_n END AS tol,
         CASE WHEN p.fine THEN p.bound_f ELSE p.bound_n END AS bound_abs,
         CASE WHEN NOT p.is_flat AND NOT p.is_elongated THEN {_dev('c.s_ax', 'p.shortest_min', 'p.shortest_max')}
         END AS f_s,
         {_dev('c.m_ax', 'p.middle_min', 'p.middle_max')} AS f_m,
         CASE WHEN NOT p.is_elongated THEN {_dev('c.l_ax', 'p.longest_min', 'p.longest_max')} END AS f_l,
         c.ext_z / greatest(c.ext_x, 1e-12) AS dw,
         c.s_ax / greatest(c.m_ax, 1e-12) AS prop
  FROM c JOIN ap AS p USING (annotation_id)
),
h AS (
  SELECT *, greatest(f_s, f_m, f_l) AS dev,
         CASE WHEN greatest(f_s, f_m, f_l) = f_s THEN 'shortest'
              WHEN greatest(f_s, f_m, f_l) = f_m THEN 'middle' ELSE 'longest' END AS worst
  FROM g
),
-- Each pass's verdict as columns, so the cross join below carries only what it writes.
v AS (
  SELECT candidate_id, annotation_id, image_id, is_flat OR is_elongated AS no_prop,
         dev, bound_abs, dev <= tol AS ok_abs,
         CASE WHEN NOT dev <= tol THEN printf(
           '%s axis %.3g m outside [%.3g, %.3g] m: ''%s'' prior %.3g-%.3g m widened %gx (%s-size category%s)',
           worst, CASE worst WHEN 'shortest' THEN s_ax WHEN 'middle' THEN m_ax ELSE l_ax END,
           {_pick('worst', 'min')} / tol, {_pick('worst', 'max')} * tol, category_id,
           {_pick('worst', 'min')}, {_pick('worst', 'max')}, tol, size_class,
           CASE WHEN fine THEN ', fine-grained source' ELSE '' END) END AS why_abs,
         dw, bound_dw, dw <= max_depth_width_ratio AS ok_dw,
         CASE WHEN NOT dw <= max_depth_width_ratio THEN printf(
           'box is %.2fx deeper along camera Z (%.3g m) than wide along camera X (%.3g m); ''%s'' allows at most %g'
           || ' (depth-stretched box)', dw, ext_z, ext_x, category_id, max_depth_width_ratio) END AS why_dw,
         prop, prop >= {pmin} AS ok_prop,
         CASE WHEN NOT prop >= {pmin} THEN printf(
           'shortest/middle axis %.3g/%.3g m = %.3g, below %g: implausibly thin for ''%s'' (neither flat nor '
           || 'elongated)', s_ax, m_ax, prop, {pmin}, category_id) END AS why_prop
  FROM h
)
SELECT CAST(candidate_id AS VARCHAR) AS candidate_id, CAST(annotation_id AS VARCHAR) AS annotation_id,
       CAST(image_id AS VARCHAR) AS image_id, 'sizes' AS stage,
       CASE k.i WHEN 0 THEN 'size_absolute' WHEN 1 THEN 'size_depth_width' ELSE 'size_proportion' END AS filter,
       CAST(CASE k.i WHEN 0 THEN dev WHEN 1 THEN dw ELSE prop END AS DOUBLE) AS value,
       CASE k.i WHEN 0 THEN bound_abs WHEN 1 THEN bound_dw ELSE '{bound_prop}' END AS bound,
       CASE k.i WHEN 0 THEN ok_abs WHEN 1 THEN ok_dw ELSE ok_prop END AS passed,
       CAST(CASE k.i WHEN 0 THEN why_abs WHEN 1 THEN why_dw ELSE why_prop END AS VARCHAR) AS reason
FROM v, unnest(CASE WHEN no_prop THEN [0, 1] ELSE [0, 1, 2] END) AS k(i)
"""


def _count_lines(counts: dict[str, tuple[int, int]], n_total: int, n_no_prior: int,
                 no_prior_cats: list[tuple[str, int]]) -> list[str]:
    lines = [f"{n_total} candidates; {n_total - n_no_prior} with a size prior, {n_no_prior} without "
             f"({len(no_prior_cats)} categories, kept unchecked)"]
    for name in FILTERS:
        checked, failed = counts.get(name, (0, 0))
        lines.append(f"{name}: {checked} checked, {failed} failed")
    if no_prior_cats:
        top = ", ".join(f"{c} ({n})" for c, n in no_prior_cats[:10])
        lines.append(f"no prior: {top}" + (" ..." if len(no_prior_cats) > 10 else ""))
    return lines


def run_size_filters(ws: Workspace, config: Config) -> TableOutcome:
    """The `sizes` stage's work: write ``filter_results`` part sizes-table.parquet, return counts."""
    cfg: SizesConfig = config["sizes"]  # type: ignore[assignment]
    priors = effective_priors(ws, config)
    # Row order of filter_results carries no meaning; dropping it lets the write stream in parallel.
    con = ws.connect(memory_limit=cfg.memory_limit, threads=cfg.threads, preserve_order=False)
    try:
        con.register("_priors", priors)
        t0 = time.perf_counter()
        ws.write_part_from_query("filter_results", PART, size_filters_sql(cfg), con, fast=True)
        t1 = time.perf_counter()
        part = ws.table_dir("filter_results") / PART
        counts = {r[0]: (int(r[1]), int(r[2])) for r in con.execute(
            "SELECT filter, count(*), count(*) FILTER (WHERE NOT passed) FROM read_parquet(?) GROUP BY filter",
            [str(part)]).fetchall()}
        gen_filter = f"WHERE list_contains({sql_list(cfg.generators)}, generator)" if cfg.generators else ""
        (n_total,) = con.execute(f"SELECT count(*) FROM {cfg.table} {gen_filter}").fetchone()  # type: ignore[misc]
        # The build side holds only annotations of categories without a prior (usually few), so this
        # probe stays cheap next to joining every candidate with every annotation again.
        no_prior = [(str(c), int(n)) for c, n in con.execute(f"""
            WITH np AS (SELECT annotation_id, category_id FROM annotations
                        WHERE category_id NOT IN (SELECT category_id FROM _priors))
            SELECT np.category_id, count(*) AS n
            FROM (SELECT annotation_id FROM {cfg.table} {gen_filter}) c JOIN np USING (annotation_id)
            GROUP BY 1 ORDER BY n DESC, 1""").fetchall()]
        t2 = time.perf_counter()
    finally:
        con.close()
    n_total = int(n_total)
    checked = counts.get("size_absolute", (0, 0))[0]
    orphans = n_total - checked - sum(n for _, n in no_prior)
    if orphans > 0:  # candidates whose annotation_id is not in annotations: no category, so no prior
        no_prior.append(("<no annotation>", orphans))
    n_no_prior = n_total - checked
    origins = dict(zip(*pc.value_counts(priors["origin"]).flatten(), strict=True)) if priors.num_rows else {}
    summary = {
        "candidates": n_total,
        "without_prior": n_no_prior,
        "categories_without_prior": len(no_prior),
        "no_prior_categories": dict(no_prior[:50]),
        "checked": {k: v[0] for k, v in counts.items()},
        "failed": {k: v[1] for k, v in counts.items()},
        "priors_by_origin": {str(k): int(v) for k, v in origins.items()},
        "priors_digest": priors_digest(priors),
        "seconds": {"filters": round(t1 - t0, 2), "counts": round(t2 - t1, 2)},
        "lines": _count_lines(counts, n_total, n_no_prior, no_prior),
    }
    return TableOutcome(rows=sum(v[0] for v in counts.values()), summary=summary)
