"""Derived views over the stage tables, registered in dependency order (a view binds the ones it reads).

- ``candidates``: every step's candidates (raw, translated, rotated) in one view.
- ``selected``: the one selection per annotation the export uses (human > vlm > policy).
- ``annotation_status``: per liftable object, its candidates, survivors of the filters, and the
  derived ``ignore3D`` with reasons (no surviving candidate, or a selection rated unacceptable).
  Every aggregate is grouped by annotation_id, so a filter on annotation_id (the exporter reads it
  in id ranges) reaches every table scan and memory stays bounded.
"""

from __future__ import annotations

from datagen.store import register_view
from stages.candidates import EVALUATION_ONLY

_EVAL_ONLY = "[" + ", ".join(f"'{g}'" for g in sorted(EVALUATION_ONLY)) + "]::VARCHAR[]"

register_view("candidates", """
SELECT * FROM candidates_raw UNION ALL BY NAME SELECT * FROM candidates_translated
UNION ALL BY NAME SELECT * FROM candidates_rotated
""")

register_view("selected", """
SELECT * EXCLUDE (rk) FROM (
  SELECT *, row_number() OVER (PARTITION BY annotation_id ORDER BY
      CASE method WHEN 'human' THEN 0 WHEN 'vlm' THEN 1 ELSE 2 END) AS rk
  FROM selections) WHERE rk = 1
""")

register_view("annotation_status", f"""
WITH c AS (SELECT candidate_id, annotation_id FROM candidates_rotated
           WHERE NOT list_contains({_EVAL_ONLY}, generator)),
f AS (SELECT annotation_id, candidate_id, bool_and(passed) AS ok,
             list(DISTINCT filter) FILTER (WHERE NOT passed) AS failed
      FROM filter_results WHERE candidate_id IS NOT NULL GROUP BY annotation_id, candidate_id),
per_ann AS (
  SELECT o.annotation_id, o.image_id, o.category_id, count(c.candidate_id) AS n_candidates,
         count(c.candidate_id) FILTER (WHERE coalesce(f.ok, true)) AS n_surviving,
         list_distinct(flatten(list(coalesce(f.failed, []::VARCHAR[])))) AS failed_filters
  FROM objects o LEFT JOIN c USING (annotation_id) LEFT JOIN f USING (annotation_id, candidate_id)
  GROUP BY o.annotation_id, o.image_id, o.category_id)
SELECT p.annotation_id, p.image_id, p.category_id, p.n_candidates, p.n_surviving,
       s.candidate_id AS selected_candidate_id, s.method AS selection_method, s.quality,
       CAST(p.n_surviving = 0 OR coalesce(s.quality LIKE 'unacceptable%', false)
            OR (s.annotation_id IS NOT NULL AND s.candidate_id IS NULL) AS INTEGER) AS ignore3D,
       list_sort(list_distinct(
         CASE WHEN p.n_candidates = 0 THEN ['no_candidates'] ELSE p.failed_filters END
         || CASE WHEN s.quality LIKE 'unacceptable%' AND s.method <> 'policy'
                 THEN [s.method || ':' || s.quality] ELSE []::VARCHAR[] END)) AS reasons
FROM per_ann p LEFT JOIN selected s USING (annotation_id)
""")
