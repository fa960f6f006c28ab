"""Cross-source linking at ingest (issue 12.10): the grid search finds exactly the pairs (and IoU values) of
the all-pairs comparison it replaced, and the links an ingest writes are the same."""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pytest

from datagen.ingest import ingest_coco, transaction
from datagen.ingest.transaction import LINK_ROUNDS, create_link_candidates
from datagen.store import Workspace
from tests.ingest_fixtures import write_image

# The all-pairs search as it was before the grid (the specification of the candidates).
REFERENCE_CANDIDATES = """
CREATE OR REPLACE TEMP TABLE link_cand AS
WITH c AS (
    SELECT n.annotation_id AS nid, e.annotation_id AS eid,
        greatest(0.0, least(n.bbox_xyxy[3], e.bbox_xyxy[3]) - greatest(n.bbox_xyxy[1], e.bbox_xyxy[1]))
      * greatest(0.0, least(n.bbox_xyxy[4], e.bbox_xyxy[4]) - greatest(n.bbox_xyxy[2], e.bbox_xyxy[2])) AS inter,
        (n.bbox_xyxy[3] - n.bbox_xyxy[1]) * (n.bbox_xyxy[4] - n.bbox_xyxy[2]) AS area_n,
        (e.bbox_xyxy[3] - e.bbox_xyxy[1]) * (e.bbox_xyxy[4] - e.bbox_xyxy[2]) AS area_e
    FROM (SELECT annotation_id, image_id, category_id, bbox_xyxy, iscrowd FROM new_ann) n
    JOIN annotations e ON n.image_id = e.image_id AND n.category_id = e.category_id
    WHERE NOT n.iscrowd AND NOT e.iscrowd AND e.link_to IS NULL AND e.source <> {source})
SELECT nid, eid, inter / (area_n + area_e - inter) AS iou FROM c
WHERE inter > 0 AND inter / (area_n + area_e - inter) >= {t}
"""


def reference_link(self, con, link_iou: float) -> int:
    """Transaction._link as it was: all pairs, then rounds of mutual best matches."""
    q = con.execute
    q(REFERENCE_CANDIDATES.format(source=f"'{self.source}'", t=repr(float(link_iou))))
    q("CREATE TEMP TABLE links (nid VARCHAR, eid VARCHAR, iou DOUBLE)")
    for _ in range(LINK_ROUNDS):
        q("""INSERT INTO links
            WITH open AS (SELECT * FROM link_cand c
                          WHERE NOT EXISTS (SELECT 1 FROM links l WHERE l.nid = c.nid OR l.eid = c.eid)),
            r AS (SELECT *, row_number() OVER (PARTITION BY nid ORDER BY iou DESC, eid) AS rn,
                            row_number() OVER (PARTITION BY eid ORDER BY iou DESC, nid) AS re FROM open)
            SELECT nid, eid, iou FROM r WHERE rn = 1 AND re = 1""")
        if not q("SELECT count(*) FROM link_cand c WHERE NOT EXISTS "
                 "(SELECT 1 FROM links l WHERE l.nid = c.nid OR l.eid = c.eid)").fetchone()[0]:
            break
    return int(q("SELECT count(*) FROM links").fetchone()[0])


def _boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    """XYXY boxes mixing scales (0.01 px to 3000 px), duplicates, nested and edge-touching boxes."""
    kind = rng.integers(0, 5, n)
    size = np.exp(rng.uniform(np.log(0.01), np.log(3000), (n, 2)))
    size[kind == 0] = rng.uniform(20, 40, (int((kind == 0).sum()), 2))
    xy = rng.uniform(-50, 500, (n, 2))
    b = np.concatenate([xy, xy + size], axis=1)
    for i in np.flatnonzero(kind == 1)[1:]:  # an exact copy of an earlier box
        b[i] = b[rng.integers(0, i)]
    for i in np.flatnonzero(kind == 2)[1:]:  # touching an earlier box's right edge (intersection 0)
        j = rng.integers(0, i)
        w = b[i, 2] - b[i, 0]
        b[i, [0, 2]] = b[j, 2], b[j, 2] + w
        b[i, [1, 3]] = b[j, [1, 3]]
    for i in np.flatnonzero(kind == 3)[1:]:  # an earlier box shrunk or grown a little (IoU near the threshold)
        j = rng.integers(0, i)
        c, h = (b[j, :2] + b[j, 2:]) / 2, (b[j, 2:] - b[j, :2]) / 2 * rng.uniform(0.7, 1.3)
        b[i] = np.concatenate([c - h, c + h])
    return b.round(rng.choice([1, 2, 6]))


def _tables(con: duckdb.DuckDBPyConnection, rng: np.random.Generator, n_new: int, n_old: int) -> None:
    """Tables new_ann and annotations: the new boxes are partly the old ones again (copied, moved, resized)."""
    old_boxes = _boxes(rng, n_old)
    old_img, old_cat = rng.integers(0, 3, n_old), rng.integers(0, 2, n_old)
    new_boxes, new_img, new_cat = _boxes(rng, n_new), rng.integers(0, 3, n_new), rng.integers(0, 2, n_new)
    again = rng.random(n_new) < 0.6
    src = rng.integers(0, n_old, n_new)[again]
    scale = rng.choice([0.0, 0.5, 2.0, 10.0], len(src))[:, None]
    w = (old_boxes[src, 2:] - old_boxes[src, :2]).repeat(2, axis=1)
    new_boxes[again] = old_boxes[src] + rng.normal(0, 0.1, (len(src), 4)) * w * scale  # scale 0: a copy
    new_img[again], new_cat[again] = old_img[src], old_cat[src]

    def table(boxes, img, cat, prefix: str, existing: bool) -> pa.Table:
        n = len(boxes)
        cols = {
            "annotation_id": [f"{prefix}:{i}" for i in range(n)],
            "image_id": [f"img{k}" for k in img],
            "category_id": [f"c{k}" for k in cat],
            "bbox_xyxy": pa.array(list(boxes), pa.list_(pa.float64(), 4)),
            "iscrowd": rng.random(n) < 0.05,
        }
        if existing:
            cols["link_to"] = [None if rng.random() > 0.05 else "x:1" for _ in range(n)]
            cols["source"] = rng.choice(["a", "z", "b"], n, p=[0.6, 0.3, 0.1]).tolist()
        return pa.table(cols)

    con.register("new_arrow", table(new_boxes, new_img, new_cat, "b", False))
    con.register("old_arrow", table(old_boxes, old_img, old_cat, "a", True))
    con.execute("CREATE OR REPLACE TEMP TABLE new_ann AS SELECT * FROM new_arrow")
    con.execute("CREATE OR REPLACE TEMP TABLE annotations AS SELECT * FROM old_arrow")


@pytest.mark.parametrize("t", [0.0, 1e-9, 0.1, 0.5, 0.7, 0.95, 1.0])
@pytest.mark.parametrize("all_pairs_max", [0, 4096, 10**9], ids=["grid", "mixed", "all_pairs"])
def test_grid_candidates_equal_all_pairs(t: float, all_pairs_max: int, monkeypatch) -> None:
    monkeypatch.setattr(transaction, "LINK_ALL_PAIRS_MAX", all_pairs_max)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        con = duckdb.connect()
        _tables(con, rng, 400 + 200 * seed, 500)  # groups of ~70-200 new x ~80 existing boxes
        con.execute(REFERENCE_CANDIDATES.format(source="'b'", t=repr(t)))
        want = con.execute("SELECT nid, eid, iou FROM link_cand ORDER BY 1, 2").fetchall()
        con.execute("DROP TABLE link_cand")
        create_link_candidates(con, "b", t)
        got = con.execute("SELECT nid, eid, iou FROM link_cand ORDER BY 1, 2").fetchall()
        assert got == want, (t, seed, len(got), len(want))
        assert len(want) > (20 if t < 1 else 5)  # the scenes do overlap
        con.close()


def _coco(path: Path, boxes: np.ndarray, cats: np.ndarray) -> Path:
    anns = [{"id": k + 1, "image_id": 1, "category_id": int(cats[k]),
             "bbox": [float(boxes[k, 0]), float(boxes[k, 1]), float(boxes[k, 2] - boxes[k, 0]),
                      float(boxes[k, 3] - boxes[k, 1])]} for k in range(len(boxes))]
    path.write_text(json.dumps({"images": [{"id": 1, "file_name": "a.png", "width": 640, "height": 480}],
                                "annotations": anns, "categories": [{"id": 1, "name": "a"}, {"id": 2, "name": "b"}]}))
    return path


def test_an_ingest_writes_the_links_of_the_all_pairs_search(tmp_path: Path, monkeypatch) -> None:
    """Crowded image, near-duplicate boxes: the links (one-to-one matching included) do not change."""
    write_image(tmp_path / "images" / "a.png", 640, 480, seed=1)
    rng = np.random.default_rng(3)
    n = 600
    xy = rng.uniform(0, 560, (n, 2)) * [1, 0.75]
    wh = rng.uniform(5, 80, (n, 2))
    first = np.concatenate([xy, xy + wh], axis=1)
    second = first + rng.normal(0, 3, first.shape)  # the same objects, boxes drawn again
    second = np.concatenate([second, first[:50] + 1.0])  # and a second copy of some: two claim one object
    cats = rng.integers(1, 3, n)
    cats_second = np.concatenate([np.where(rng.random(n) < 0.9, cats, 3 - cats), cats[:50]])
    second[:, [0, 2]] = second[:, [0, 2]].clip(0, 640)
    second[:, [1, 3]] = second[:, [1, 3]].clip(0, 480)
    keep = (second[:, 2] - second[:, 0] > 1) & (second[:, 3] - second[:, 1] > 1)
    second, cats_second = second[keep], cats_second[keep]
    a = _coco(tmp_path / "a.json", first, cats)
    b = _coco(tmp_path / "b.json", second, cats_second)
    links = {}
    for name, link in (("grid", transaction.Transaction._link), ("reference", reference_link)):
        monkeypatch.setattr(transaction.Transaction, "_link", link)
        ws = Workspace.init(tmp_path / name)
        ingest_coco(ws, a, tmp_path / "images", "a")
        report = ingest_coco(ws, b, tmp_path / "images", "b", config=ws.config(["ingest.link_iou=0.5"]))
        rows = ws.query("SELECT annotation_id, link_to FROM annotations WHERE source = 'b'").to_pylist()
        links[name] = {r["annotation_id"]: r["link_to"] for r in rows}
        links[name + "_n"] = report.annotations_linked
    assert links["grid"] == links["reference"]
    assert 300 < links["grid_n"] == links["reference_n"] < len(second)
