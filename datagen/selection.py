"""The policy selection of one candidate per annotation (stage `select`; table `selections_policy`, method policy).

Among candidates that survived every filter (no failed ``filter_results`` row), excluding the
evaluation-only generators: the first generator in ``generator_priority``, then the lowest
optimisation loss (the ``cap`` stage ranks the same way). Generators not listed come after, by
name. The default priority (:data:`DEFAULT_PRIORITY`) puts the paper's five in the order of their
human rejection rates and ours where their measured quality puts them (see :class:`SelectConfig`).
An annotation with no survivor gets a row with candidate_id null and quality
``unacceptable_3d``, with the failed filters as reasons. Human and VLM selections (later stages)
take precedence over policy rows wherever both exist (view ``selected``).
"""

from __future__ import annotations

from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import TableOutcome
from datagen.models.registry import GeneratorNames, evaluation_only_generators
from datagen.sqltext import sql_list
from datagen.store import Workspace

POLICY_TABLE = "selections_policy"
DEFAULT_PRIORITY = ["ransac_pca", "prior_fit", "sam3d", "mesh_complete", "labelany3d", "3dmood", "detany3d"]


class SelectConfig(Section):
    """Policy selection of one candidate per annotation (and the cap's ranking).

    The paper's candidate models on its human-annotated train set (Table "Pipeline validation"):

    ============  ===============  ==========================
    model         selection share  human rejection rate
    ============  ===============  ==========================
    SAM-3D        40.4%            17.3%
    RANSAC-PCA    28.2%            12.5%
    DetAny3D      14.5%            42.9%
    LabelAny3D    13.0%            21.3%
    3D-MOOD        3.8%            25.7%
    ============  ===============  ==========================

    The default order is ascending rejection rate: ransac_pca, sam3d, labelany3d, 3dmood, detany3d.
    Ours are placed by a rejection rate estimated from their quality against ransac_pca, measured
    the same way (refined boxes, ``datagen eval candidates``, three ``synth --preset eval`` seeds):
    rejection(g) ~ 12.5% x (1 - acc(g)) / (1 - acc(ransac_pca)), acc the share with 3D IoU >= 0.25
    or >= 0.5. ``prior_fit`` estimates below ransac_pca's 12.5% on synthetic scenes, whose sizes
    come from the same ranges as the builtin priors (an advantage real photos do not give it), so it
    goes right after ransac_pca rather than before; ``mesh_complete`` estimates about SAM-3D's 17%,
    and goes right after it (the paper's measured model first on a tie), before LabelAny3D.
    """

    generator_priority: GeneratorNames = Field(
        DEFAULT_PRIORITY,
        description="preferred generators first (paper's: ascending human rejection rate, ransac_pca 12.5%, sam3d "
        "17.3%, labelany3d 21.3%, 3dmood 25.7%, detany3d 42.9%; ours placed by their measured quality: prior_fit "
        "after ransac_pca, mesh_complete after sam3d); registered generators only (a typo would rank last "
        "silently); unlisted ones (imports under other names) rank last",
    )


def priority_order_sql(priority: list[str], alias: str = "c") -> str:
    """The ORDER BY terms ranking one annotation's candidates (alias ``alias``): the first generator in
    ``priority`` first, generators not listed after (by name), then the lowest loss, then the id.
    Shared by the selection and the candidate cap, so the cap keeps what the selection would prefer."""
    prio = sql_list(priority)
    return (f"coalesce(nullif(list_position({prio}, {alias}.generator), 0), 1000), {alias}.generator, "
            f"{alias}.loss ASC NULLS LAST, {alias}.candidate_id")


def select_sql(cfg: SelectConfig) -> str:
    eval_only = sql_list(sorted(evaluation_only_generators()))
    return f"""
WITH failed AS (
  SELECT candidate_id, list_sort(list(DISTINCT filter)) AS filters
  FROM filter_results WHERE candidate_id IS NOT NULL AND NOT passed GROUP BY candidate_id),
ranked AS (
  SELECT c.annotation_id, c.candidate_id,
         row_number() OVER (PARTITION BY c.annotation_id ORDER BY {priority_order_sql(cfg.generator_priority)}) AS rk
  FROM final_candidates c LEFT JOIN failed f USING (candidate_id)
  WHERE f.candidate_id IS NULL AND NOT list_contains({eval_only}, c.generator)),
why AS (
  SELECT c.annotation_id, list_sort(list_distinct(flatten(list(f.filters)))) AS reasons
  FROM final_candidates c JOIN failed f USING (candidate_id)
  WHERE NOT list_contains({eval_only}, c.generator) GROUP BY c.annotation_id)
SELECT o.annotation_id, r.candidate_id, 'policy' AS method,
       CASE WHEN r.candidate_id IS NULL THEN 'unacceptable_3d' END AS quality,
       CASE WHEN r.candidate_id IS NOT NULL THEN []::VARCHAR[]
            ELSE coalesce(nullif(w.reasons, []), ['no_candidates']) END AS reasons
FROM objects o
LEFT JOIN (SELECT * FROM ranked WHERE rk = 1) r USING (annotation_id)
LEFT JOIN why w USING (annotation_id)
ORDER BY o.annotation_id
"""


def run_select(ws: Workspace, config: Config) -> TableOutcome:
    """The `select` stage's work: write ``selections_policy`` part select-table.parquet, return counts."""
    cfg: SelectConfig = config["select"]  # type: ignore[assignment]
    con = ws.connect()
    try:
        ws.write_part_from_query(POLICY_TABLE, "select-table.parquet", select_sql(cfg), con)
        n, chosen = con.execute(
            f"SELECT count(*), count(candidate_id) FROM {POLICY_TABLE}").fetchall()[0]
        by_gen = con.execute(
            f"SELECT c.generator, count(*) FROM {POLICY_TABLE} s JOIN final_candidates c USING (candidate_id) "
            "GROUP BY 1 ORDER BY 2 DESC").fetchall()
    finally:
        con.close()
    lines = [f"{chosen} of {n} annotations have a selected box ("
             + ", ".join(f"{g} {k}" for g, k in by_gen) + f"); {n - chosen} ignore3D"]
    return TableOutcome(rows=int(n), summary={"selected": int(chosen), "lines": lines})
