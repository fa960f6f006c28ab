"""`sample`: three-phase balanced val/test sampling on a generated 20K-image workspace.

The workspace is written directly as table parts (vectorised, no pipeline run): COCO files with
COCO and LVIS annotations (some LVIS boxes linked to COCO ones, some files also listed under a
second image row with the same ``file_key``), Objects365 files, V3Det files (and a few COCO files
that also carry V3Det boxes), ~1000 categories with a long tail, per-file depth profiles and scenes,
policy selections with some failures and human overrides.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from datagen.engine.runner import run_stages
from datagen.sampling import SampleConfig, sample_splits, split_problems
from datagen.store import Workspace
from schemas import (
    AnnotationRow,
    ImageRow,
    RotatedCandidateRow,
    SelectionHumanRow,
    SelectionPolicyRow,
    arrow_schema,
    columns_to_table,
)

N_CATS = 1000
N_RARE = 20  # categories 980..999: one or two files each, all in COCO files
BUDGET = 1500
TARGET_DEPTH = [0.5, 0.25, 0.2, 0.05]
TARGET_SOURCE = {"coco": 0.2, "lvis": 0.4, "objects365": 0.4}


def _table(model, n: int, cols: dict) -> pa.Table:
    """A table of ``model`` from the given columns; every other (nullable) column is null."""
    full = {}
    for f in arrow_schema(model):
        full[f.name] = cols[f.name] if f.name in cols else pa.nulls(n, f.type)
    return columns_to_table(model, full)


def _fixed(values: np.ndarray, size: int, typ: pa.DataType) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)).cast(typ.value_type), size)


def make_sampling_workspace(
    root: Path, seed: int = 0, scenes: bool = True, scale: int = 1,
) -> tuple[Workspace, dict]:
    """Write images, annotations, candidates_rotated and selections parts; return the workspace and facts.

    ``scale`` multiplies the file counts (20K image rows at 1), for the benchmark.
    """
    rng = np.random.default_rng(seed)
    ws = Workspace.init(root)
    n_coco, n_dup, n_o365, n_v3 = 7000 * scale, 200 * scale, 9000 * scale, 3800 * scale
    img_src = np.array(["coco"] * n_coco + ["lvis"] * n_dup + ["objects365"] * n_o365 + ["v3det"] * n_v3)
    local = np.concatenate([np.arange(n_coco), np.arange(n_dup), np.arange(n_o365), np.arange(n_v3)])
    image_id = np.char.add(np.char.add(img_src, ":"), local.astype(str))
    file_src = np.where(img_src == "lvis", "coco", img_src)  # the duplicates are rows of COCO files
    file_key = np.char.add(np.char.add(file_src, "-file-"), local.astype(str))
    n_img = len(image_id)
    # Depth profile per file (near, street, outdoor, landscape) with scene labels that follow it.
    profile = rng.choice(4, size=n_img, p=[0.5, 0.28, 0.16, 0.06])
    profile[n_coco:n_coco + n_dup] = profile[:n_dup]
    kinds = np.array(["indoor", "street", "park", "mountain"])
    scene = np.char.add(kinds[profile], rng.integers(0, 12, n_img).astype(str))
    images = _table(ImageRow, n_img, {
        "image_id": image_id, "file_key": file_key, "file_path": np.char.add("/data/", image_id),
        "width": np.full(n_img, 640), "height": np.full(n_img, 480), "shard": np.arange(n_img) // 64,
        "ingest_batch": np.full(n_img, "b0"), "scene": scene if scenes else pa.nulls(n_img, pa.string()),
    })
    ws.write_part("images", "ingest-000000.parquet", images)

    # Annotations: per image row, Poisson counts; sources per file type.
    n_ann_img = rng.poisson(4, n_img) + 1
    n_ann_img[n_coco:n_coco + n_dup] = rng.poisson(1.5, n_dup) + 1
    img_of = np.repeat(np.arange(n_img), n_ann_img)
    n_ann = len(img_of)
    src = img_src[img_of].copy()
    coco_rows = src == "coco"
    src[coco_rows] = np.where(rng.random(coco_rows.sum()) < 0.4, "coco", "lvis")
    mixed_v3 = rng.choice(n_coco, 100 * scale, replace=False)  # COCO files that also carry a V3Det box
    ranks = np.arange(N_CATS - N_RARE)
    zipf = 1.0 / (ranks + 60.0) ** 0.8  # long tail, yet ~8+ files for the tail of the frequent set
    cat = np.empty(n_ann, dtype=np.int64)
    for s, n_cat in (("coco", 80), ("lvis", N_CATS - N_RARE), ("objects365", 365), ("v3det", N_CATS - N_RARE)):
        rows = np.flatnonzero(src == s)
        p = zipf[:n_cat] / zipf[:n_cat].sum()
        cat[rows] = rng.choice(n_cat, size=len(rows), p=p)
    # Rare categories: each on one or two LVIS annotations of distinct COCO files.
    lvis_rows = np.flatnonzero(src == "lvis")
    rare_rows = rng.choice(lvis_rows, 30, replace=False)
    rare_cat = np.concatenate([np.arange(N_CATS - N_RARE, N_CATS), np.arange(N_CATS - N_RARE, N_CATS - N_RARE + 10)])
    cat[rare_rows] = rare_cat
    # Depth per annotation around its file's profile centre.
    centre = np.array([4.0, 17.0, 50.0, 160.0])[profile[img_of]]
    depth = centre * np.exp(rng.normal(0, 0.45, n_ann))
    ann_id = np.char.add(np.char.add(src, ":a"), np.arange(n_ann).astype(str))
    # LVIS twins of 20% of COCO boxes (linked: not objects), and a few crowd regions.
    twins = np.flatnonzero(src == "coco")
    twins = twins[rng.random(len(twins)) < 0.2]
    crowd = rng.random(n_ann) < 0.01
    extra_v3 = len(mixed_v3)
    all_img = np.concatenate([img_of, img_of[twins], mixed_v3])
    all_src = np.concatenate([src, np.full(len(twins), "lvis"), np.full(extra_v3, "v3det")])
    all_cat = np.concatenate([cat, cat[twins], rng.integers(0, 50, extra_v3)])
    all_id = np.concatenate([ann_id, np.char.add("lvis:t", np.arange(len(twins)).astype(str)),
                             np.char.add("v3det:m", np.arange(extra_v3).astype(str))])
    link = np.concatenate([np.full(n_ann, None, dtype=object), ann_id[twins].astype(object),
                           np.full(extra_v3, None, dtype=object)])
    iscrowd = np.concatenate([crowd, np.zeros(len(twins) + extra_v3, bool)])
    n_all = len(all_id)
    box = np.tile(np.array([10.0, 10.0, 50.0, 60.0]), (n_all, 1))
    annotations = _table(AnnotationRow, n_all, {
        "annotation_id": all_id, "image_id": image_id[all_img], "shard": all_img // 64, "source": all_src,
        "source_annotation_id": all_id, "category_id": np.char.add("cat", np.char.zfill(all_cat.astype(str), 4)),
        "bbox_xyxy": _fixed(box, 4, arrow_schema(AnnotationRow).field("bbox_xyxy").type),
        "area": np.full(n_all, 2000.0), "iscrowd": iscrowd, "link_to": pa.array(link, pa.string()),
        "ingest_batch": np.full(n_all, "b0"),
    })
    ws.write_part("annotations", "ingest-000000.parquet", annotations)

    # Objects are the unlinked, non-crowd ones of the first n_ann rows (the extra V3Det boxes too).
    obj = np.flatnonzero(~crowd)
    has_cand = rng.random(len(obj)) > 0.08
    cand_obj = obj[has_cand]
    cand_id = np.char.add(ann_id[cand_obj], "|ransac_pca")
    nc = len(cand_obj)
    cschema = arrow_schema(RotatedCandidateRow)
    centre3 = np.stack([np.zeros(nc), np.zeros(nc), depth[cand_obj]], 1)
    cands = _table(RotatedCandidateRow, nc, {
        "candidate_id": cand_id, "annotation_id": ann_id[cand_obj], "image_id": image_id[img_of[cand_obj]],
        "shard": img_of[cand_obj] // 64, "generator": np.full(nc, "ransac_pca"), "step": np.full(nc, "rotated"),
        "center_cam": _fixed(centre3, 3, cschema.field("center_cam").type),
        "dimensions": _fixed(np.ones((nc, 3)), 3, cschema.field("dimensions").type),
        "R_cam": pa.FixedSizeListArray.from_arrays(
            _fixed(np.tile(np.eye(3).reshape(-1), nc), 3, cschema.field("R_cam").type.value_type), 3),
        "n_points": np.full(nc, 100), "occlusion_ratio": np.zeros(nc),
        "diagnostics": pa.MapArray.from_arrays(np.zeros(nc + 1, np.int32), pa.array([], pa.string()),
                                               pa.array([], pa.float64())),
    })
    ws.write_part("candidates_rotated", "rotate-000000.parquet", cands)
    # Policy rows for every object; human rows for 10%: 70% good_fit, 30% unacceptable_2d.
    pol_cand = np.full(len(obj), None, dtype=object)
    pol_cand[has_cand] = cand_id
    human = np.flatnonzero(has_cand & (rng.random(len(obj)) < 0.1))
    bad_human = human[rng.random(len(human)) < 0.3]
    h_quality = np.where(np.isin(human, bad_human), "unacceptable_2d", "good_fit")
    h_cand = np.where(np.isin(human, bad_human), None, pol_cand[human]).astype(object)
    pol = _table(SelectionPolicyRow, len(obj), {
        "annotation_id": ann_id[obj], "candidate_id": pa.array(pol_cand, pa.string()),
        "method": np.array(["policy"] * len(obj)),
        "quality": pa.array(np.where(has_cand, None, "unacceptable_3d").astype(object), pa.string()),
        "reasons": pa.array([[]] * len(obj), pa.list_(pa.string())),
    })
    ws.write_part("selections_policy", "select-table.parquet", pol)
    hum = _table(SelectionHumanRow, len(human), {
        "annotation_id": ann_id[obj[human]], "candidate_id": pa.array(h_cand, pa.string()),
        "method": np.array(["human"] * len(human)), "quality": pa.array(h_quality.astype(object), pa.string()),
        "reasons": pa.array([[]] * len(human), pa.list_(pa.string())),
    })
    ws.write_part("selections_human", "human-test.parquet", hum)
    return ws, {"bad_human": ann_id[obj[bad_human]]}


def _config(ws: Workspace, *sets: str):
    return ws.config([f"sample.val_images={BUDGET}", f"sample.test_images={BUDGET}", *sets])


POOL_SQL = """
SELECT s.annotation_id, o.image_id, i.file_key, o.category_id, o.source, c.center_cam[3] AS depth_m
FROM selected s JOIN objects o USING (annotation_id) JOIN candidates_rotated c ON c.candidate_id = s.candidate_id
JOIN images i ON i.image_id = o.image_id
WHERE s.candidate_id IS NOT NULL AND coalesce(s.quality NOT LIKE 'unacceptable%', true)
  AND o.source IN ('coco', 'lvis', 'objects365')
  AND i.file_key NOT IN (SELECT i2.file_key FROM annotations a JOIN images i2 USING (image_id)
                         WHERE a.source = 'v3det')
"""


@pytest.fixture(scope="module")
def sampled(tmp_path_factory):
    ws, facts = make_sampling_workspace(tmp_path_factory.mktemp("sample") / "ws")
    report = sample_splits(ws, _config(ws))
    return ws, facts, report


def _split_annotations(ws: Workspace, split: str) -> pa.Table:
    return ws.query(f"SELECT p.* FROM ({POOL_SQL}) p JOIN splits s USING (image_id) WHERE s.split = ?", [split])


def test_every_category_patched_and_shares_near_targets(sampled):
    ws, _, report = sampled
    taken: set[str] = set()
    for split in ("val", "test"):
        # Categories with >= 3 files in what the split could draw from (the pool less earlier splits).
        avail = ws.query(f"""
SELECT category_id, count(DISTINCT file_key) AS n FROM ({POOL_SQL}) p
WHERE NOT list_contains(?, file_key) GROUP BY 1""", [sorted(taken)]).to_pylist()
        got = {r["category_id"]: r["n"] for r in ws.query(
            "SELECT category_id, count(DISTINCT p.file_key) AS n FROM (" + POOL_SQL + ") p "
            "JOIN splits s USING (image_id) WHERE s.split = ? GROUP BY 1", [split]).to_pylist()}
        short = [r["category_id"] for r in avail if r["n"] >= 3 and got.get(r["category_id"], 0) < 3]
        assert not short, f"{split}: categories under 3 files although the pool has 3: {short[:10]}"
        assert all(got.get(r["category_id"], 0) == r["n"] for r in avail if r["n"] < 3)
        anns = _split_annotations(ws, split)
        depth = np.digitize(anns["depth_m"].to_numpy(), [10.0, 35.0, 100.0])
        shares = np.bincount(depth, minlength=4) / len(depth)
        assert np.abs(shares - TARGET_DEPTH).max() < 0.05, (split, shares)
        src = anns["source"].to_numpy(zero_copy_only=False)
        for name, want in TARGET_SOURCE.items():
            assert abs((src == name).mean() - want) < 0.05, (split, name, (src == name).mean())
        summ = report.split(split)
        assert summ.n_files >= BUDGET and summ.n_files <= BUDGET + 50
        assert summ.phases["cover"] > 0 and summ.phases["fill"] > 0
        assert summ.n_annotations == anns.num_rows
        taken |= set(anns["file_key"].to_pylist())


def test_disjoint_by_file_and_no_v3det(sampled):
    ws, facts, _ = sampled
    clash = ws.query("""
SELECT i.file_key FROM splits s JOIN images i USING (image_id) GROUP BY 1 HAVING count(DISTINCT s.split) > 1""")
    assert clash.num_rows == 0
    # Every image row of a sampled file is listed (nothing of it is left in train).
    left = ws.query("""
SELECT i.image_id FROM images i WHERE i.file_key IN (SELECT i2.file_key FROM splits s JOIN images i2 USING (image_id))
  AND i.image_id NOT IN (SELECT image_id FROM splits)""")
    assert left.num_rows == 0
    assert ws.query("SELECT count(*) AS n FROM splits WHERE image_id LIKE 'lvis:%'").to_pylist()[0]["n"] > 0
    assert split_problems(ws) == []
    v3 = ws.query("SELECT count(*) AS n FROM annotations a JOIN splits s USING (image_id) WHERE a.source = 'v3det'")
    assert v3.to_pylist()[0]["n"] == 0
    phases = set(ws.query("SELECT DISTINCT phase FROM splits").column("phase").to_pylist())
    assert phases <= {"cover", "fill", "patch"} and {"cover", "fill"} <= phases
    cats = ws.query("SELECT sum(n_annotations) AS n FROM split_categories WHERE split = 'val'").to_pylist()[0]["n"]
    assert cats == _split_annotations(ws, "val").num_rows


def test_pool_prefers_human_selection(sampled):
    ws, facts, report = sampled
    assert report.pool_annotations == ws.query(f"SELECT count(*) AS n FROM ({POOL_SQL})").to_pylist()[0]["n"]
    # The human-rejected boxes had a policy candidate: the human verdict is what keeps them out.
    policy_only = ws.query(
        "SELECT count(*) AS n FROM selections WHERE method = 'policy' AND candidate_id IS NOT NULL"
        " AND list_contains(?, annotation_id)", [facts["bad_human"].tolist()]).to_pylist()[0]["n"]
    assert policy_only == len(facts["bad_human"]) > 0
    assert report.split("val").n_scenes >= 40


def test_rare_categories_marked(sampled):
    ws, _, report = sampled
    rows = ws.query("SELECT * FROM split_categories").to_pylist()
    assert rows and all(r["rare_category"] == (r["n_images"] < 3) for r in rows)
    for split in ("val", "test"):
        got = {r["category_id"]: r["n"] for r in ws.query(
            "SELECT category_id, count(DISTINCT p.file_key) AS n FROM (" + POOL_SQL + ") p "
            "JOIN splits s USING (image_id) WHERE s.split = ? GROUP BY 1", [split]).to_pylist()}
        mine = {r["category_id"]: r["n_images"] for r in rows if r["split"] == split}
        assert mine == got
        assert report.split(split).n_rare == sum(n < 3 for n in got.values())
    rare_val = {r["category_id"] for r in rows if r["split"] == "val" and r["rare_category"]}
    assert rare_val & {f"cat{c:04d}" for c in range(N_CATS - N_RARE, N_CATS)}


def test_report_text_lists_achieved_and_target(sampled):
    _, _, report = sampled
    text = report.format_report()
    for word in ("[val]", "[test]", "achieved", "target", "<10m", ">=100m", "objects365", "rare", "scenes"):
        assert word in text, word


def test_deterministic_and_seeded(sampled, tmp_path):
    ws, _, _ = sampled
    before = ws.query("SELECT * FROM splits ORDER BY image_id").to_pylist()
    sample_splits(ws, _config(ws))
    assert ws.query("SELECT * FROM splits ORDER BY image_id").to_pylist() == before
    sample_splits(ws, _config(ws, "sample.seed=7"))
    other = ws.query("SELECT * FROM splits ORDER BY image_id").to_pylist()
    assert other != before
    # Resampling test alone keeps val and draws test from the files val left.
    rep = sample_splits(ws, _config(ws), splits=("test",))
    assert [s.split for s in rep.splits] == ["test"] and "kept existing split val" in rep.format_report()
    val_now = ws.query("SELECT * FROM splits WHERE split = 'val' ORDER BY image_id").to_pylist()
    assert val_now == [r for r in other if r["split"] == "val"]
    assert split_problems(ws) == []
    assert ws.query("SELECT count(DISTINCT split) AS n FROM split_categories").to_pylist()[0]["n"] == 2


def test_stage_without_scenes_small(tmp_path):
    ws, _ = make_sampling_workspace(tmp_path / "ws", seed=1, scenes=False)
    rep = run_stages(ws, ["sample"], overrides=["sample.val_images=300", "sample.test_images=300"])
    assert rep.ok, rep.stages[0].failures
    lines = rep.stages[0].summary["lines"]
    assert any("[val]" in line for line in lines) and not any("scenes" in line for line in lines)
    n = ws.query("SELECT split, count(*) AS n FROM splits GROUP BY 1 ORDER BY 1").to_pylist()
    assert [r["split"] for r in n] == ["test", "val"]


def test_config_rejects_bad_shares():
    with pytest.raises(ValueError, match="depth_shares"):
        SampleConfig(depth_shares=[0.5, 0.5])
    with pytest.raises(ValueError, match="source_shares"):
        SampleConfig(source_shares={"coco": 0.5})
    with pytest.raises(ValueError, match="increasing"):
        SampleConfig(depth_edges_m=[10.0, 5.0, 100.0])


def test_human_pool_balances_over_present_sources(tmp_path):
    """human_pool: drawn by the same sampler from the files val/test left, with equal source shares over
    every source present (V3Det included) unless human_pool_source_shares says otherwise; categories
    covered once (human_pool_min_per_category 1), so the long tail does not outgrow the budget."""
    ws, _ = make_sampling_workspace(tmp_path / "ws", seed=1, scenes=False)
    sets = ["sample.val_images=300", "sample.test_images=300", "sample.human_pool_images=600"]
    sample_splits(ws, ws.config(sets))
    rep = sample_splits(ws, ws.config(sets), splits=("human_pool",))
    hp = rep.split("human_pool")
    assert set(hp.sources) == {"coco", "lvis", "objects365", "v3det"}
    for src, (got, want) in hp.sources.items():
        assert want == pytest.approx(0.25) and abs(got - want) < 0.05, (src, got)
    assert hp.phases.get("patch", 0) == 0 and 600 <= hp.n_files <= 610
    assert rep.pool_files > 0 and "kept existing split val" in rep.format_report()
    assert split_problems(ws) == []  # disjoint by file from val and test
    vt = ws.query("SELECT split, count(*) AS n FROM splits GROUP BY 1").to_pylist()
    assert {r["split"] for r in vt} == {"val", "test", "human_pool"}
    # given shares: only those sources, near their targets
    rep = sample_splits(ws, ws.config([*sets, "sample.human_pool_source_shares={coco = 0.25, objects365 = 0.75}"]),
                        splits=("human_pool",))
    hp = rep.split("human_pool")
    assert set(hp.sources) == {"coco", "objects365"}
    assert abs(hp.sources["objects365"][0] - 0.75) < 0.1
    src = ws.query("SELECT DISTINCT a.source FROM annotations a JOIN splits s USING (image_id) "
                   "WHERE s.split = 'human_pool' AND a.source = 'v3det'").num_rows
    assert src == 0
