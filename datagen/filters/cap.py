"""The candidate cap (stage `cap`): at most five surviving candidates per annotation.

The paper shows annotators (and the VLM) up to five candidates per 2D annotation. After the rule
and size filters, an annotation's surviving candidates (no failed ``filter_results`` row;
evaluation-only generators are never counted) are ranked exactly as the selection ranks them
(``select.generator_priority``, then the lowest loss; :func:`datagen.selection.priority_order_sql`)
and each one beyond ``cap.max_candidates`` gets a failed ``filter_results`` row, filter
``candidate_cap``, value = its rank. Nothing is deleted: raising the cap and rerunning brings them
back.
"""

from __future__ import annotations

from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import TableOutcome
from datagen.models.registry import evaluation_only_generators
from datagen.selection import SelectConfig, priority_order_sql
from datagen.sqltext import sql_list, sql_str
from datagen.store import Workspace

CAP_FILTER = "candidate_cap"
PART = "cap-table.parquet"


class CapConfig(Section):
    """How many candidates per annotation go on to scoring and the annotators (ranked by select.generator_priority)."""

    max_candidates: int = Field(5, ge=1, description="surviving candidates kept per annotation (paper: up to five)")


def cap_sql(cfg: CapConfig, priority: list[str]) -> str:
    """The ``filter_results`` rows of the candidates beyond the cap (FilterResultRow columns)."""
    eval_only = sql_list(sorted(evaluation_only_generators()))
    return f"""
WITH failed AS (
  SELECT DISTINCT candidate_id FROM filter_results
  WHERE candidate_id IS NOT NULL AND NOT passed AND filter <> '{CAP_FILTER}'),
ranked AS (
  SELECT c.candidate_id, c.annotation_id, c.image_id,
         row_number() OVER (PARTITION BY c.annotation_id ORDER BY {priority_order_sql(priority)}) AS rk,
         count(*) OVER (PARTITION BY c.annotation_id) AS n
  FROM final_candidates c ANTI JOIN failed f USING (candidate_id)
  WHERE NOT list_contains({eval_only}, c.generator))
SELECT candidate_id, annotation_id, image_id, 'cap' AS stage, '{CAP_FILTER}' AS filter, CAST(rk AS DOUBLE) AS value,
       '<= {cfg.max_candidates}' AS bound, false AS passed,
       'rank ' || rk || ' of ' || n || ' surviving candidates by select.generator_priority; at most '
         || {cfg.max_candidates} || ' per annotation' AS reason
FROM ranked WHERE rk > {cfg.max_candidates}
ORDER BY annotation_id, rk
"""


def run_cap(ws: Workspace, config: Config) -> TableOutcome:
    """The `cap` stage's work: write ``filter_results`` part cap-table.parquet, return counts."""
    cfg: CapConfig = config["cap"]  # type: ignore[assignment]
    sel: SelectConfig = config["select"]  # type: ignore[assignment]
    con = ws.connect()
    try:
        ws.write_part_from_query("filter_results", PART, cap_sql(cfg, sel.generator_priority), con)
        part = sql_str(ws.table_dir("filter_results") / PART)
        n, anns = con.execute(f"SELECT count(*), count(DISTINCT annotation_id) FROM read_parquet({part})").fetchall()[0]
    finally:
        con.close()
    lines = [f"{n} candidates beyond {cfg.max_candidates} per annotation capped ({anns} annotations)"]
    return TableOutcome(rows=int(n), summary={"capped": int(n), "lines": lines})
