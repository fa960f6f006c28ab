"""Derived views over the tables, created in every workspace connection and in ``catalog.duckdb``.

A view declares the tables or views it reads (``reads``): the engine derives the stage graph
through them, and the store creates views after the ones they read.

- ``categories``: one row per vocabulary entry (category_id), merging every source's view of it.
- ``objects``: one row per canonical object — an annotation that is not linked to an earlier
  source's annotation and is not a crowd region — with the 3D box and mask of a linked annotation
  when it has none of its own, and the ids of the annotations linked to it. Later stages lift
  ``objects``.
- ``candidates``: every step's candidates (raw, translated, rotated) in one view.
- ``final_candidates``: the candidates after the last refinement step; the filters, the selection,
  sampling, export, stats and evaluation read this view, never a step's table by name.
- ``selections``: ``UNION ALL BY NAME`` of the per-stage selection tables ``selections_policy``
  (stage ``select``), ``selections_vlm`` (``vlm_select``), ``selections_small_upgrade``
  (``small_upgrade``) and ``selections_human`` (``tasks ingest``; its extra columns annotator_id,
  batch_id, task_id, judgement_id are null on the other rows). A table no stage wrote yet holds
  only its zero-row schema part, so it reads as empty.
- ``selected``: the one selection per annotation the export uses: human > vlm > geometric > policy;
  within one method a row with a candidate before one without, a ``small_upgrade`` row first.
  ``vlm_select`` writes a row for every annotation it scored (a candidate, or none with reason
  ``vlm_below_threshold``), so the policy row applies only where no scorer ran.
- ``annotation_status``: per liftable object, its candidates, survivors of the filters, the
  selected candidate, its method and quality, ``score_total`` (the scorer's total of the selected
  candidate: the ``geometric`` scorer's for a geometric selection, else ``vlm``'s, else the other
  one's; NULL when not scored or none selected), and the derived ``ignore3D`` with ``reasons``.
  ``ignore3D`` = 1 when any of:

  1. no candidate survived the candidate-level filters, unless the selected row is a
     ``small_upgrade`` (reason ``small_upgrade`` with a candidate: it overrides ``small_object``,
     whose reason is then dropped);
  2. the selection is rated ``unacceptable_*`` (reason ``<method>:<quality>`` unless policy,
     e.g. ``human:unacceptable_3d``);
  3. the selected row has candidate_id NULL (a policy row with no survivor, or a ``vlm_select``
     row with reason ``vlm_below_threshold``, which is added to the reasons: never valid through
     the policy fallback, which it outranks);
  4. an annotation-level ``filter_results`` row (candidate_id NULL) failed, e.g. ``depicted`` or
     ``composite``: its filter name is a reason.

  ``reasons`` also list the filters failed by any candidate (``no_candidates`` when none), sorted.
  Every aggregate is grouped by annotation_id, so a filter on annotation_id (the exporter reads it
  in id ranges) reaches every table scan and memory stays bounded.
- ``size_priors_effective``: one prior per category, user > llm > builtin (rows of the table only).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from datagen.sqltext import sql_list


@dataclass(frozen=True)
class View:
    name: str
    sql: str | Callable[[], str]  # a callable is evaluated when the view is created
    reads: tuple[str, ...]

    def text(self) -> str:
        return self.sql() if callable(self.sql) else self.sql


VIEWS: dict[str, View] = {}


def register_view(name: str, sql: str | Callable[[], str], reads: tuple[str, ...]) -> None:
    """Declare view ``name`` over the tables and views in ``reads``."""
    VIEWS[name] = View(name, sql, tuple(reads))


def views_in_order() -> list[View]:
    """Every view after the views it reads."""
    out: list[View] = []
    seen: set[str] = set()

    def visit(v: View) -> None:
        if v.name in seen:
            return
        seen.add(v.name)
        for r in v.reads:
            if r in VIEWS:
                visit(VIEWS[r])
        out.append(v)

    for v in list(VIEWS.values()):
        visit(v)
    return out


def _evaluation_only() -> str:
    from datagen.models.registry import evaluation_only_generators

    return sql_list(sorted(evaluation_only_generators()))


CATEGORIES_SQL = """
SELECT category_id,
       category_id AS name,
       list_sort(list_filter(list_distinct(flatten(list(synonyms)) || list(name)),
                             lambda s: s <> category_id)) AS synonyms,
       list(struct_pack(source := source, id := source_category_id) ORDER BY source, source_category_id)
           AS source_ids,
       min(frequency) AS frequency
FROM category_sources
GROUP BY category_id
"""

OBJECTS_SQL = """
SELECT a.* REPLACE (coalesce(a.gt_box3d, l.gt_box3d) AS gt_box3d,
                   coalesce(a.mask_rle, l.mask_rle) AS mask_rle),
       coalesce(l.linked_ids, CAST([] AS VARCHAR[])) AS linked_ids
FROM annotations a
LEFT JOIN (
    SELECT link_to,
           list(annotation_id ORDER BY annotation_id) AS linked_ids,
           arg_min(gt_box3d, annotation_id) FILTER (WHERE gt_box3d IS NOT NULL) AS gt_box3d,
           arg_min(mask_rle, annotation_id) FILTER (WHERE mask_rle IS NOT NULL) AS mask_rle
    FROM annotations
    WHERE link_to IS NOT NULL
    GROUP BY link_to
) l ON l.link_to = a.annotation_id
WHERE a.link_to IS NULL AND NOT a.iscrowd
"""

FINAL_CANDIDATES_TABLE = "candidates_rotated"

register_view("categories", CATEGORIES_SQL, reads=("category_sources",))
register_view("objects", OBJECTS_SQL, reads=("annotations",))

register_view("candidates", """
SELECT * FROM candidates_raw UNION ALL BY NAME SELECT * FROM candidates_translated
UNION ALL BY NAME SELECT * FROM candidates_rotated
""", reads=("candidates_raw", "candidates_translated", "candidates_rotated"))

register_view("final_candidates", f"SELECT * FROM {FINAL_CANDIDATES_TABLE}", reads=(FINAL_CANDIDATES_TABLE,))

SELECTION_TABLES = ("selections_policy", "selections_vlm", "selections_small_upgrade", "selections_human")
# Rank of each method in ``selected``: a lower rank wins.
METHOD_RANK_SQL = "CASE method WHEN 'human' THEN 0 WHEN 'vlm' THEN 1 WHEN 'geometric' THEN 2 ELSE 3 END"

register_view("selections", "\nUNION ALL BY NAME\n".join(f"SELECT * FROM {t}" for t in SELECTION_TABLES),
              reads=SELECTION_TABLES)

register_view("selected", f"""
SELECT * EXCLUDE (rk) FROM (
  SELECT *, row_number() OVER (PARTITION BY annotation_id ORDER BY {METHOD_RANK_SQL},
      candidate_id IS NULL, list_contains(reasons, 'small_upgrade') DESC, candidate_id) AS rk
  FROM selections) WHERE rk = 1
""", reads=("selections",))


def _annotation_status_sql() -> str:
    return f"""
WITH c AS (SELECT candidate_id, annotation_id FROM final_candidates
           WHERE NOT list_contains({_evaluation_only()}, generator)),
f AS (SELECT annotation_id, candidate_id, bool_and(passed) AS ok,
             list(DISTINCT filter) FILTER (WHERE NOT passed) AS failed
      FROM filter_results WHERE candidate_id IS NOT NULL GROUP BY annotation_id, candidate_id),
af AS (SELECT annotation_id, list(DISTINCT filter) AS failed
       FROM filter_results WHERE candidate_id IS NULL AND NOT passed GROUP BY annotation_id),
sc AS (SELECT candidate_id, min(total) FILTER (WHERE scorer = 'vlm') AS total_vlm,
              min(total) FILTER (WHERE scorer = 'geometric') AS total_geometric
       FROM candidate_scores GROUP BY candidate_id),
per_ann AS (
  SELECT o.annotation_id, o.image_id, o.category_id, count(c.candidate_id) AS n_candidates,
         count(c.candidate_id) FILTER (WHERE coalesce(f.ok, true)) AS n_surviving,
         list_distinct(flatten(list(coalesce(f.failed, []::VARCHAR[])))) AS failed_filters
  FROM objects o LEFT JOIN c USING (annotation_id) LEFT JOIN f USING (annotation_id, candidate_id)
  GROUP BY o.annotation_id, o.image_id, o.category_id),
j AS (
  SELECT p.*, s.annotation_id IS NOT NULL AS has_sel, s.candidate_id AS sel_cand, s.method, s.quality,
         coalesce(s.reasons, []::VARCHAR[]) AS sel_reasons, coalesce(af.failed, []::VARCHAR[]) AS ann_failed,
         s.candidate_id IS NOT NULL AND list_contains(coalesce(s.reasons, []::VARCHAR[]), 'small_upgrade')
             AS upgraded,
         CASE WHEN s.method = 'geometric' THEN coalesce(sc.total_geometric, sc.total_vlm)
              ELSE coalesce(sc.total_vlm, sc.total_geometric) END AS score_total
  FROM per_ann p LEFT JOIN selected s USING (annotation_id) LEFT JOIN af USING (annotation_id)
  LEFT JOIN sc ON sc.candidate_id = s.candidate_id)
SELECT annotation_id, image_id, category_id, n_candidates, n_surviving,
       sel_cand AS selected_candidate_id, method AS selection_method, quality,
       CAST(score_total AS INTEGER) AS score_total,
       CAST((n_surviving = 0 AND NOT upgraded) OR coalesce(quality LIKE 'unacceptable%', false)
            OR (has_sel AND sel_cand IS NULL) OR len(ann_failed) > 0 AS INTEGER) AS ignore3D,
       list_sort(list_distinct(
         CASE WHEN n_candidates = 0 THEN ['no_candidates']
              WHEN upgraded THEN list_filter(failed_filters, lambda x: x <> 'small_object')
              ELSE failed_filters END
         || ann_failed
         || CASE WHEN quality LIKE 'unacceptable%' AND method <> 'policy'
                 THEN [method || ':' || quality] ELSE []::VARCHAR[] END
         || CASE WHEN method IN ('vlm', 'geometric') AND sel_cand IS NULL
                 THEN list_filter(sel_reasons, lambda x: x = 'vlm_below_threshold') ELSE []::VARCHAR[] END)) AS reasons
FROM j
"""


register_view("annotation_status", _annotation_status_sql,
              reads=("final_candidates", "filter_results", "objects", "selected", "candidate_scores"))

ORIGIN_RANK_SQL = "CASE origin WHEN 'user' THEN 0 WHEN 'llm' THEN 1 ELSE 2 END"


def effective_priors_sql(source: str) -> str:
    """SQL of one row per category from priors relation ``source``: user > llm > builtin, newest first."""
    return (
        f"SELECT * EXCLUDE (_rank) FROM (SELECT *, row_number() OVER (PARTITION BY category_id "
        f"ORDER BY {ORIGIN_RANK_SQL}, updated_at DESC) AS _rank FROM {source}) WHERE _rank = 1"
    )


register_view("size_priors_effective", effective_priors_sql("size_priors"), reads=("size_priors",))
