"""Each paper threshold of vlm_select and small_upgrade is a config default, flipped by a crafted case.

Crafted ``candidate_scores`` rows (and, for the small objects, crafted candidates with a chosen
generator and projected-box IoU, flagged ``small_object``) on a copy of the session workspace; the
stages' SQL is run directly with the defaults and with each key changed.
"""

from __future__ import annotations

import hashlib
import shutil

import pyarrow as pa
import pytest

from schemas import CandidateScoreRow, FilterResultRow, SelectionHumanRow, columns_to_table, rows_to_table

URL = ["vlm.base_url='http://127.0.0.1:9/v1'"]  # configured; never called (the scores are crafted)


def _score(a: str, c: str, total: int, category: int = 1) -> CandidateScoreRow:
    rest = total - category
    crit = {}
    for k in ("scale", "translation", "shape", "rotation", "tilt"):
        crit[k] = min(2, rest)
        rest -= crit[k]
    assert rest == 0
    return CandidateScoreRow(annotation_id=a, candidate_id=c, scorer="vlm", model="crafted", prompt_version="v1",
                             category=category, **crit, total=total, reply=None)


@pytest.fixture(scope="module")
def crafted(vlm_workspace, tmp_path_factory):
    from datagen.store import Workspace

    root = tmp_path_factory.mktemp("thr")
    shutil.copytree(vlm_workspace.root, root / "ws")
    ws = Workspace.open(root / "ws")
    surv = ws.query("""
        WITH f AS (SELECT DISTINCT candidate_id FROM filter_results WHERE candidate_id IS NOT NULL AND NOT passed)
        SELECT annotation_id, list(candidate_id ORDER BY generator) AS cands, list(generator ORDER BY generator) AS gens
        FROM final_candidates WHERE candidate_id NOT IN (SELECT candidate_id FROM f)
          AND generator IN ('ransac_pca', 'prior_fit', 'mesh_complete')
        GROUP BY annotation_id HAVING count(DISTINCT generator) >= 2 AND list_contains(list(generator), 'ransac_pca')
        ORDER BY annotation_id""").to_pylist()
    assert len(surv) >= 4
    b = surv[:4]
    used = {r["annotation_id"] for r in b}
    scores = []
    for r, total in zip(b[:2], (11, 10), strict=True):  # b1: 11, b2: 10 (best of its candidates)
        a = r["annotation_id"]
        scores += [_score(a, r["cands"][0], total), _score(a, r["cands"][1], total - 2)]
    tie = dict(zip(b[2]["gens"], b[2]["cands"], strict=True))  # b3: 11 for ransac_pca and another generator
    other = next(g for g in tie if g != "ransac_pca")
    scores += [_score(b[2]["annotation_id"], tie["ransac_pca"], 11), _score(b[2]["annotation_id"], tie[other], 11)]
    scores.append(_score(b[3]["annotation_id"], b[3]["cands"][0], 11))  # b4: a human selection exists
    ws.write_part("selections_human", "test.parquet", rows_to_table(SelectionHumanRow, [SelectionHumanRow(
        annotation_id=b[3]["annotation_id"], candidate_id=b[3]["cands"][0], method="human", quality="good_fit",
        annotator_id="ann1")]))

    # Small objects: a category with two objects in one image and one in another (the cap case), and six
    # other objects (other categories) for the per-candidate rules.
    objs = ws.query("SELECT annotation_id, image_id, category_id FROM objects ORDER BY annotation_id").to_pylist()
    objs = [o for o in objs if o["annotation_id"] not in used]
    by_cat: dict[str, dict[str, list[str]]] = {}
    for o in objs:
        by_cat.setdefault(o["category_id"], {}).setdefault(o["image_id"], []).append(o["annotation_id"])
    cap_cat = next(c for c, ims in sorted(by_cat.items())
                   if len(ims) >= 2 and any(len(v) >= 2 for v in ims.values()))
    ims = by_cat[cap_cat]
    img_p = next(i for i in sorted(ims) if len(ims[i]) >= 2)
    img_q = next(i for i in sorted(ims) if i != img_p)
    cap_group = {img_p: ims[img_p][:2], img_q: ims[img_q][:1]}
    singles = [o["annotation_id"] for o in objs if o["category_id"] != cap_cat][:6]
    assert len(singles) == 6
    cases = {  # name -> (annotation, generator, iou2d, total, category)
        "t11_low_iou": (singles[0], "ransac_pca", 0.1, 11, 1),
        "t10_iou06": (singles[1], "sam3d", 0.6, 10, 1),
        "t10_iou04": (singles[2], "labelany3d", 0.4, 10, 1),
        "t9": (singles[3], "ransac_pca", 0.9, 9, 1),
        "t10_cat0": (singles[4], "ransac_pca", 0.9, 10, 0),
        "gen_prior_fit": (singles[5], "prior_fit", 0.9, 11, 1),
    }
    for img, anns in cap_group.items():
        for k, a in enumerate(anns):
            cases[f"cap_{img}_{k}"] = (a, "ransac_pca", 0.9, 11, 1)
    template = ws.query("SELECT * FROM candidates_rotated LIMIT 1").to_pylist()[0]
    small_anns = {a for a, *_ in cases.values()}
    info = {o["annotation_id"]: o for o in objs}
    rows = []
    for name, (a, gen, iou, total, cat) in cases.items():
        cid = f"{a}:crafted:{name}"
        rows.append({**template, "candidate_id": cid, "annotation_id": a, "image_id": info[a]["image_id"],
                     "generator": gen, "iou2d": iou})
        scores.append(_score(a, cid, total, cat))
    from schemas import arrow_schema, table_model
    schema = arrow_schema(table_model("candidates_rotated"))
    ws.write_part("candidates_rotated", "rotate-crafted.parquet", pa.Table.from_pylist(rows, schema=schema))
    all_c = ws.query(f"SELECT candidate_id, annotation_id, image_id FROM final_candidates WHERE annotation_id IN "
                     f"({', '.join(repr(a) for a in sorted(small_anns))})").to_pylist()
    fr = {k: [r[k] for r in all_c] for k in ("candidate_id", "annotation_id", "image_id")}
    n = len(all_c)
    ws.write_part("filter_results", "crafted-small.parquet", columns_to_table(FilterResultRow, {
        **fr, "stage": ["rules"] * n, "filter": ["small_object"] * n, "value": [0.001] * n, "bound": [">= 0.005"] * n,
        "passed": [False] * n, "reason": ["2D box covers less than the minimum share of the image"] * n}))
    ws.write_part("candidate_scores", "crafted.parquet", rows_to_table(CandidateScoreRow, scores))
    return {"ws": ws, "b": b, "tie": tie, "cases": cases, "cap_group": cap_group, "cap_cat": cap_cat}


def _vlm_select(ws, *sets: str) -> dict[str, dict]:
    from datagen.vlm.selection import run_vlm_select

    run_vlm_select(ws, ws.config(URL + list(sets)))
    return {r["annotation_id"]: r for r in ws.query("SELECT * FROM selections_vlm").to_pylist()}


def _upgrades(ws, *sets: str) -> set[str]:
    from datagen.vlm.selection import run_small_upgrade

    run_small_upgrade(ws, ws.config(URL + list(sets)))
    rows = ws.query("SELECT * FROM selections_small_upgrade").to_pylist()
    assert all(r["method"] == "vlm" and r["reasons"] == ["small_upgrade"] and r["candidate_id"] for r in rows)
    return {r["annotation_id"] for r in rows}


def test_vlm_select_keeps_totals_greater_than_10(crafted):
    ws, b = crafted["ws"], crafted["b"]
    sel = _vlm_select(ws)
    b1, b2, b3, b4 = (r["annotation_id"] for r in b)
    assert sel[b1]["candidate_id"] == b[0]["cands"][0] and sel[b1]["method"] == "vlm"
    assert sel[b2]["candidate_id"] is None and sel[b2]["reasons"] == ["vlm_below_threshold"]
    assert sel[b3]["candidate_id"] == crafted["tie"]["ransac_pca"]  # tie: generator priority
    assert b4 not in sel  # a human selection: not the VLM's to select
    st = {r["annotation_id"]: r for r in ws.query("SELECT * FROM annotation_status").to_pylist()}
    assert st[b2]["ignore3D"] == 1 and "vlm_below_threshold" in st[b2]["reasons"]  # not valid via the policy row
    assert st[b1]["ignore3D"] == 0 and st[b1]["score_total"] == 11 and st[b1]["selection_method"] == "vlm"
    assert st[b4]["selection_method"] == "human" and st[b4]["score_total"] == 11
    # Flipped: a total of 10 is enough with total_greater_than = 9.
    sel = _vlm_select(ws, "vlm_select.total_greater_than=9")
    assert sel[b2]["candidate_id"] == b[1]["cands"][0]
    _vlm_select(ws)


def test_small_upgrade_paper_rules_each_flipped(crafted):
    ws, cases = crafted["ws"], crafted["cases"]
    a = {k: v[0] for k, v in cases.items()}
    cap = {x for anns in crafted["cap_group"].values() for x in anns}
    up = _upgrades(ws)
    assert up == {a["t11_low_iou"], a["t10_iou06"]} | cap  # 11 exempt from IoU; 10 needs IoU >= 0.5
    assert a["t10_iou04"] not in up and a["t9"] not in up and a["t10_cat0"] not in up and a["gen_prior_fit"] not in up
    assert a["t10_iou06"] not in _upgrades(ws, "small_upgrade.iou_at_min_total=0.7")
    assert a["t10_iou04"] in _upgrades(ws, "small_upgrade.iou_at_min_total=0.3")
    assert a["t9"] in _upgrades(ws, "small_upgrade.min_total=9")
    assert a["t10_cat0"] in _upgrades(ws, "small_upgrade.category=0")
    assert a["gen_prior_fit"] in _upgrades(ws, "small_upgrade.generators=['prior_fit']")
    # The per-category cap takes whole images: with 2, either both objects of one image or the other
    # image's one, in the fixed hash order, never one of the pair.
    group = crafted["cap_group"]
    order = sorted(group, key=lambda i: (hashlib.md5(i.encode()).hexdigest(), i))
    first = group[order[0]]
    want = set(first) if len(first) <= 2 else set()
    got = _upgrades(ws, "small_upgrade.per_category_cap=2") & cap
    assert got == want and len(got) in (1, 2)
    assert _upgrades(ws, "small_upgrade.per_category_cap=1") & cap == (set(first) if len(first) == 1 else set())
    # An upgrade overrides small_object in annotation_status.
    _upgrades(ws)
    st = {r["annotation_id"]: r for r in ws.query("SELECT * FROM annotation_status").to_pylist()}
    s = st[a["t11_low_iou"]]
    assert s["ignore3D"] == 0 and "small_object" not in s["reasons"] and s["score_total"] == 11
    assert s["selected_candidate_id"] == f"{a['t11_low_iou']}:crafted:t11_low_iou"
    t = st[a["t9"]]
    assert t["ignore3D"] == 1 and "small_object" in t["reasons"]
