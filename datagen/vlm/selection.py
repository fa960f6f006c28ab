"""Stages ``vlm_select`` and ``small_upgrade``: selections from the candidate scores (SQL over the tables).

``vlm_select`` (per annotation without a human selection, among its scored candidates that passed
every filter): the highest total, ties by ``select.generator_priority`` then the lowest loss (ours);
kept when its total > ``vlm_select.total_greater_than`` (paper: 10). One ``selections_vlm`` row per
scored annotation: method = the scorer (``vlm`` or ``geometric``) with the candidate, or
candidate_id NULL with reason ``vlm_below_threshold`` (ignore3D; it outranks the policy row).

``small_upgrade`` (objects flagged ``small_object``, the candidates whose only failure is that flag):
a candidate qualifies with total >= ``min_total`` (10), category = ``category`` (1) and a generator in
``generators`` (labelany3d, sam3d, ransac_pca); at total = min_total it also needs the projected
box's 2D IoU with the annotation box (``iou2d`` of the candidate) >= ``iou_at_min_total`` (0.5); a
higher total is exempt. The best qualifying candidate per annotation (same ranking as vlm_select)
is an upgrade; at most ``per_category_cap`` (1,500) per category, whole images at a time (images in
a fixed hash order; an image whose upgrades would pass the cap is left out, so one image's
annotations are never split). An upgrade is a ``selections_small_upgrade`` row (method = the
scorer, reason ``small_upgrade``) that overrides the small_object flag in ``annotation_status``.
"""

from __future__ import annotations

from datagen.config import Config
from datagen.engine.contract import TableOutcome
from datagen.selection import SelectConfig, priority_order_sql
from datagen.sqltext import sql_list, sql_str
from datagen.store import Workspace
from datagen.vlm.config import SmallUpgradeConfig, VlmSelectConfig
from datagen.vlm.scoring import resolve_scorer

VLM_SELECT_PART = "vlm_select-table.parquet"
SMALL_UPGRADE_PART = "small_upgrade-table.parquet"

_FAILS = """fails AS (SELECT candidate_id, list(DISTINCT filter) AS failed FROM filter_results
               WHERE candidate_id IS NOT NULL AND NOT passed GROUP BY candidate_id)"""


def vlm_select_sql(scorer: str, cfg: VlmSelectConfig, sel: SelectConfig) -> str:
    return f"""
WITH {_FAILS},
s AS (SELECT cs.annotation_id, cs.candidate_id, cs.total, c.generator, c.loss
      FROM candidate_scores cs JOIN final_candidates c USING (candidate_id)
      WHERE cs.scorer = {sql_str(scorer)}
        AND cs.candidate_id NOT IN (SELECT candidate_id FROM fails)
        AND cs.annotation_id NOT IN (SELECT annotation_id FROM selections_human)),
best AS (SELECT * EXCLUDE (rk) FROM (
  SELECT *, row_number() OVER (PARTITION BY annotation_id
                               ORDER BY total DESC, {priority_order_sql(sel.generator_priority)}) AS rk
  FROM s c) WHERE rk = 1)
SELECT annotation_id,
       CASE WHEN total > {int(cfg.total_greater_than)} THEN candidate_id END AS candidate_id,
       {sql_str(scorer)} AS method, CAST(NULL AS VARCHAR) AS quality,
       CASE WHEN total > {int(cfg.total_greater_than)} THEN []::VARCHAR[] ELSE ['vlm_below_threshold'] END
           AS reasons
FROM best ORDER BY annotation_id
"""


def small_upgrade_sql(scorer: str, cfg: SmallUpgradeConfig, sel: SelectConfig) -> str:
    cap = int(cfg.per_category_cap)
    capped = f"WHERE running <= {cap}" if cap > 0 else ""
    return f"""
WITH {_FAILS},
small AS (SELECT DISTINCT annotation_id FROM filter_results
          WHERE filter = 'small_object' AND candidate_id IS NOT NULL AND NOT passed),
q AS (SELECT cs.annotation_id, cs.candidate_id, cs.total, c.generator, c.loss, c.image_id, o.category_id
      FROM candidate_scores cs JOIN final_candidates c USING (candidate_id)
      JOIN objects o ON o.annotation_id = cs.annotation_id
      LEFT JOIN fails f USING (candidate_id)
      WHERE cs.scorer = {sql_str(scorer)}
        AND cs.annotation_id IN (SELECT annotation_id FROM small)
        AND cs.annotation_id NOT IN (SELECT annotation_id FROM selections_human)
        AND len(list_filter(coalesce(f.failed, []::VARCHAR[]), lambda x: x <> 'small_object')) = 0
        AND cs.total >= {int(cfg.min_total)} AND cs.category = {int(cfg.category)}
        AND list_contains({sql_list(cfg.generators)}, c.generator)
        AND (cs.total > {int(cfg.min_total)} OR coalesce(c.iou2d, -1.0) >= {float(cfg.iou_at_min_total)})),
best AS (SELECT * EXCLUDE (rk) FROM (
  SELECT *, row_number() OVER (PARTITION BY annotation_id
                               ORDER BY total DESC, {priority_order_sql(sel.generator_priority)}) AS rk
  FROM q c) WHERE rk = 1),
per_image AS (SELECT category_id, image_id, count(*) AS n FROM best GROUP BY ALL),
run AS (SELECT *, sum(n) OVER (PARTITION BY category_id ORDER BY md5(image_id), image_id
                               ROWS BETWEEN UNBOUNDED PRECEDING AND CURRENT ROW) AS running
        FROM per_image),
kept AS (SELECT category_id, image_id FROM run {capped})
SELECT b.annotation_id, b.candidate_id, {sql_str(scorer)} AS method, CAST(NULL AS VARCHAR) AS quality,
       ['small_upgrade'] AS reasons
FROM best b JOIN kept k USING (category_id, image_id)
ORDER BY b.annotation_id
"""


def _skip(ws: Workspace, table: str, part: str, why: str) -> TableOutcome:
    ws.remove_parts(table, part)
    return TableOutcome(rows=0, summary={"skipped": why, "lines": [why]}, message=why)


def run_vlm_select(ws: Workspace, config: Config) -> TableOutcome:
    """The `vlm_select` stage's work: write ``selections_vlm``."""
    scorer, why = resolve_scorer(config)
    if scorer is None:
        return _skip(ws, "selections_vlm", VLM_SELECT_PART, why)
    cfg: VlmSelectConfig = config["vlm_select"]  # type: ignore[assignment]
    con = ws.connect()
    try:
        path = ws.write_part_from_query("selections_vlm", VLM_SELECT_PART,
                                        vlm_select_sql(scorer, cfg, config["select"]), con)  # type: ignore[arg-type]
        n, chosen = con.execute(f"SELECT count(*), count(candidate_id) FROM read_parquet({sql_str(path)})").fetchone()
    finally:
        con.close()
    lines = [f"{n} scored annotations: {chosen} with a {scorer} selection (total > {cfg.total_greater_than}), "
             f"{n - chosen} vlm_below_threshold (ignore3D)"]
    return TableOutcome(rows=int(n), summary={"selected": int(chosen), "below": int(n - chosen), "lines": lines})


def run_small_upgrade(ws: Workspace, config: Config) -> TableOutcome:
    """The `small_upgrade` stage's work: write ``selections_small_upgrade``."""
    scorer, why = resolve_scorer(config)
    if scorer is None:
        return _skip(ws, "selections_small_upgrade", SMALL_UPGRADE_PART, why)
    cfg: SmallUpgradeConfig = config["small_upgrade"]  # type: ignore[assignment]
    con = ws.connect()
    try:
        path = ws.write_part_from_query("selections_small_upgrade", SMALL_UPGRADE_PART,
                                        small_upgrade_sql(scorer, cfg, config["select"]), con)  # type: ignore[arg-type]
        n = con.execute(f"SELECT count(*) FROM read_parquet({sql_str(path)})").fetchone()[0]
        small = con.execute("SELECT count(DISTINCT annotation_id) FROM filter_results WHERE filter = 'small_object' "
                            "AND candidate_id IS NOT NULL AND NOT passed").fetchone()[0]
    finally:
        con.close()
    lines = [f"{n} of {small} small objects upgraded (cap {cfg.per_category_cap} per category)"]
    return TableOutcome(rows=int(n), summary={"upgraded": int(n), "small_objects": int(small), "lines": lines})
