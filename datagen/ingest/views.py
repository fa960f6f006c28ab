"""Derived views over the ingest tables, registered with the workspace store.

``categories``: one row per vocabulary entry (category_id), merging every source's view of it.
``objects``: one row per canonical object — an annotation that is not linked to an earlier source's
annotation and is not a crowd region — with the 3D box and mask of a linked annotation when it has
none of its own, and the ids of the annotations linked to it. Later stages lift ``objects``.
"""

from __future__ import annotations

from datagen.store import register_view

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

register_view("categories", CATEGORIES_SQL)
register_view("objects", OBJECTS_SQL)
