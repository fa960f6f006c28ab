"""The `sizes` stage's three passes on crafted candidates: values, bounds, pass/fail and reasons."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen.engine.contract import TABLE_SHARD, TableOutcome
from datagen.engine.planner import Planner
from datagen.engine.runner import run_stages
from datagen.filters.sizes import PART, run_size_filters
from datagen.geometry.boxes import box_corners, rot_y
from datagen.priors import effective_priors, import_priors
from datagen.priors.table import builtin_prior_rows
from datagen.store import Workspace
from schemas import AnnotationRow, RotatedCandidateRow, SizePriorRow, arrow_schema, rows_to_table
from schemas.candidates import FilterResultRow

EYE = np.eye(3).tolist()


def prior(cid: str, s: tuple[float, float], m: tuple[float, float], lo: tuple[float, float], *, flat: bool = False,
          elongated: bool = False, ratio: float = 3.0, size_class: str = "fixed", origin: str = "user") -> SizePriorRow:
    return SizePriorRow(category_id=cid, name=cid, shortest_min=s[0], shortest_max=s[1], middle_min=m[0],
                        middle_max=m[1], longest_min=lo[0], longest_max=lo[1], is_flat=flat, is_elongated=elongated,
                        max_depth_width_ratio=ratio, size_class=size_class, origin=origin,
                        updated_at="2025-01-01T00:00:00+00:00")


def ann(aid: str, cat: str, source: str = "coco") -> AnnotationRow:
    return AnnotationRow(annotation_id=aid, image_id="img:0", shard=0, source=source, source_annotation_id=aid,
                         category_id=cat, bbox_xyxy=[0, 0, 10, 10], area=100.0, ingest_batch="b0")


def cand(aid: str, whl: tuple[float, float, float], R: list | None = None,
         gen: str = "ransac_pca") -> RotatedCandidateRow:
    return RotatedCandidateRow(candidate_id=f"{aid}|{gen}", annotation_id=aid, image_id="img:0", shard=0,
                               generator=gen, step="rotated", center_cam=[0.0, 0.0, 4.0], dimensions=list(whl),
                               R_cam=R if R is not None else EYE, n_points=100, occlusion_ratio=0.0)


def make_ws(root: Path, anns: list[AnnotationRow], cands: list[RotatedCandidateRow], priors: list[SizePriorRow],
            sets: tuple[str, ...] = ("priors.builtin=false",)) -> tuple[Workspace, list[str]]:
    ws = Workspace.init(root)
    ws.write_part("annotations", "ingest-b0.parquet", rows_to_table(AnnotationRow, anns))
    ws.write_part("candidates_rotated", "rotate-000000.parquet", rows_to_table(RotatedCandidateRow, cands))
    if priors:
        ws.write_part("size_priors", "user.parquet", rows_to_table(SizePriorRow, priors))
    return ws, list(sets)


def run(ws: Workspace, sets: list[str]) -> tuple[TableOutcome, dict[tuple[str, str], dict]]:
    out = run_size_filters(ws, ws.config(sets))
    rows = ws.query("SELECT * FROM filter_results WHERE stage = 'sizes'").to_pylist()
    return out, {(r["candidate_id"], r["filter"]): r for r in rows}


CHAIR = prior("chair", (0.4, 0.6), (0.45, 0.6), (0.8, 1.0))


def test_absolute_pass_and_fail_with_reason(tmp_path):
    anns = [ann("a1", "chair"), ann("a2", "chair"), ann("a3", "chair")]
    cands = [cand("a1", (0.5, 0.9, 0.55)),  # sorted 0.5, 0.55, 0.9: inside every range
             cand("a2", (0.5, 2.0, 0.55)),  # longest 2.0 > 1.0 * 1.5
             cand("a3", (0.5, 0.9, 0.25))]  # shortest 0.25 < 0.4 / 1.5, middle 0.5 ok
    ws, sets = make_ws(tmp_path / "ws", anns, cands, [CHAIR])
    out, res = run(ws, sets)
    ok, big, small = (res[(f"a{i}|ransac_pca", "size_absolute")] for i in (1, 2, 3))
    assert ok["passed"] and ok["value"] <= 1.0 and ok["reason"] is None and ok["bound"] == "<= 1.5"
    assert not big["passed"] and big["value"] == pytest.approx(2.0)
    assert "longest axis 2 m outside [0.533, 1.5] m" in big["reason"] and "fixed-size" in big["reason"]
    assert not small["passed"] and small["value"] == pytest.approx(0.4 / 0.25)
    assert small["reason"].startswith("shortest axis 0.25 m")
    assert out.summary["failed"]["size_absolute"] == 2 and out.summary["checked"]["size_absolute"] == 3
    assert any("size_absolute: 3 checked, 2 failed" in line for line in out.summary["lines"])
    assert all(r["stage"] == "sizes" for r in res.values())


def test_variable_size_tolerance_is_wider(tmp_path):
    chair_var = prior("chair", (0.4, 0.6), (0.45, 0.6), (0.8, 1.0), size_class="variable")
    ws, sets = make_ws(tmp_path / "ws", [ann("a1", "chair"), ann("a2", "chair")],
                       [cand("a1", (0.5, 2.0, 0.55)), cand("a2", (0.5, 3.5, 0.55))], [chair_var])
    _, res = run(ws, sets)
    assert res[("a1|ransac_pca", "size_absolute")]["passed"]  # 2.0 <= 1.0 * 3
    failed = res[("a2|ransac_pca", "size_absolute")]
    assert not failed["passed"] and failed["bound"] == "<= 3" and "variable-size" in failed["reason"]


def test_fine_grained_source_relaxes_tolerance(tmp_path):
    anns = [ann("c1", "chair", "coco"), ann("v1", "chair", "v3det")]
    cands = [cand("c1", (0.5, 2.2, 0.55)), cand("v1", (0.5, 2.2, 0.55))]
    ws, sets = make_ws(tmp_path / "ws", anns, cands, [CHAIR])
    _, res = run(ws, sets)
    coco, v3det = res[("c1|ransac_pca", "size_absolute")], res[("v1|ransac_pca", "size_absolute")]
    assert not coco["passed"] and coco["bound"] == "<= 1.5"
    assert v3det["passed"] and v3det["bound"] == "<= 2.5"
    # Per-source config: with coco fine-grained and v3det not, the verdicts swap.
    _, res = run(ws, [*sets, 'sizes.fine_grained_sources=["coco"]'])
    assert res[("c1|ransac_pca", "size_absolute")]["passed"]
    v = res[("v1|ransac_pca", "size_absolute")]
    assert not v["passed"] and "fine-grained" not in v["reason"]


def test_fine_grained_reason_mentions_source(tmp_path):
    ws, sets = make_ws(tmp_path / "ws", [ann("v1", "chair", "v3det")], [cand("v1", (0.5, 2.8, 0.55))], [CHAIR])
    _, res = run(ws, sets)
    r = res[("v1|ransac_pca", "size_absolute")]
    assert not r["passed"] and "fine-grained source" in r["reason"] and "2.5x" in r["reason"]


def test_flat_category_skips_shortest_axis(tmp_path):
    monitor = prior("monitor", (0.02, 0.1), (0.3, 0.6), (0.4, 0.8), flat=True, ratio=10.0)
    box = prior("box", (0.02, 0.1), (0.3, 0.6), (0.4, 0.8), ratio=10.0)
    anns = [ann("m1", "monitor"), ann("b1", "box")]
    thick = (0.5, 0.5, 0.6)  # shortest 0.5 is 5x the shortest range's max
    ws, sets = make_ws(tmp_path / "ws", anns, [cand("m1", thick), cand("b1", thick)], [monitor, box])
    _, res = run(ws, sets)
    assert res[("m1|ransac_pca", "size_absolute")]["passed"]
    non_flat = res[("b1|ransac_pca", "size_absolute")]
    assert not non_flat["passed"] and non_flat["reason"].startswith("shortest axis")
    # The proportion pass does not apply to flat categories; it does to the box.
    assert ("m1|ransac_pca", "size_proportion") not in res
    assert ("b1|ransac_pca", "size_proportion") in res


def test_elongated_category_checks_middle_axis_only(tmp_path):
    pole = prior("pole", (0.03, 0.1), (0.03, 0.1), (1.0, 3.0), elongated=True, ratio=50.0)
    anns = [ann("p1", "pole"), ann("p2", "pole"), ann("p3", "pole")]
    cands = [cand("p1", (0.05, 20.0, 0.06)),  # longest 20 m: skipped
             cand("p2", (0.001, 2.0, 0.06)),  # shortest 1 mm: skipped
             cand("p3", (0.05, 2.0, 1.0))]  # middle 1.0 m > 0.1 * 1.5
    ws, sets = make_ws(tmp_path / "ws", anns, cands, [pole])
    _, res = run(ws, sets)
    assert res[("p1|ransac_pca", "size_absolute")]["passed"]
    assert res[("p2|ransac_pca", "size_absolute")]["passed"]
    bad = res[("p3|ransac_pca", "size_absolute")]
    assert not bad["passed"] and bad["reason"].startswith("middle axis 1 m")
    assert ("p1|ransac_pca", "size_proportion") not in res


def test_depth_width_ratio_from_corners(tmp_path):
    # W spans local z = camera Z when R = I: a 1.6 m deep, 0.4 m wide box is 4x deeper than wide.
    wide = prior("box", (0.1, 2.0), (0.1, 2.0), (0.1, 2.0), ratio=3.0, size_class="variable")
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R_rand = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                       [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                       [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    anns = [ann("d1", "box"), ann("d2", "box"), ann("d3", "box")]
    cands = [cand("d1", (1.6, 0.5, 0.4)), cand("d2", (1.6, 0.5, 0.4), rot_y(np.pi / 2).tolist()),
             cand("d3", (1.1, 0.5, 0.3), R_rand.tolist())]
    ws, sets = make_ws(tmp_path / "ws", anns, cands, [wide])
    _, res = run(ws, sets)
    deep = res[("d1|ransac_pca", "size_depth_width")]
    assert not deep["passed"] and deep["value"] == pytest.approx(4.0) and deep["bound"] == "<= 3"
    assert "deeper along camera Z" in deep["reason"] and "depth-stretched" in deep["reason"]
    turned = res[("d2|ransac_pca", "size_depth_width")]
    assert turned["passed"] and turned["value"] == pytest.approx(0.25) and turned["reason"] is None
    corners = box_corners(np.zeros(3), np.array([1.1, 0.5, 0.3]), R_rand)
    ext = corners.max(0) - corners.min(0)
    assert res[("d3|ransac_pca", "size_depth_width")]["value"] == pytest.approx(ext[2] / ext[0])


def test_axis_proportion(tmp_path):
    loose = prior("box", (0.001, 2.0), (0.1, 2.0), (0.1, 2.0), size_class="variable", ratio=50.0)
    anns = [ann("t1", "box"), ann("t2", "box")]
    cands = [cand("t1", (0.01, 0.5, 0.6)), cand("t2", (0.1, 0.5, 0.6))]
    ws, sets = make_ws(tmp_path / "ws", anns, cands, [loose])
    _, res = run(ws, sets)
    thin = res[("t1|ransac_pca", "size_proportion")]
    assert not thin["passed"] and thin["value"] == pytest.approx(0.02) and thin["bound"] == ">= 0.05"
    assert "implausibly thin" in thin["reason"]
    assert res[("t1|ransac_pca", "size_absolute")]["passed"]  # only the proportion catches it
    assert res[("t2|ransac_pca", "size_proportion")]["passed"]
    _, res = run(ws, [*sets, "sizes.min_axis_proportion=0.01"])
    assert res[("t1|ransac_pca", "size_proportion")]["passed"]


def test_no_prior_candidates_are_kept_and_counted(tmp_path):
    anns = [ann("a1", "chair"), ann("u1", "unicorn"), ann("u2", "unicorn")]
    cands = [cand("a1", (0.5, 0.9, 0.55)), cand("u1", (5, 5, 5)), cand("u2", (5, 5, 5), gen="other")]
    ws, sets = make_ws(tmp_path / "ws", anns, cands, [CHAIR])
    out, res = run(ws, sets)
    assert not any(k[0].startswith("u") for k in res)
    assert out.summary["candidates"] == 3 and out.summary["without_prior"] == 2
    assert out.summary["no_prior_categories"] == {"unicorn": 2}
    assert any("without (1 categories" in line for line in out.summary["lines"])
    assert out.rows == 3  # chair candidate: absolute, depth-width, proportion


def test_generators_and_builtin_priors(tmp_path):
    anns = [ann("a1", "chair"), ann("s1", "sofa"), ann("c1", "couch")]
    cands = [cand("a1", (0.5, 0.9, 0.55)), cand("a1", (0.5, 9.0, 0.55), gen="tight_pca_baseline"),
             cand("s1", (0.9, 0.8, 2.0)), cand("c1", (0.9, 0.8, 2.0))]
    ws, _ = make_ws(tmp_path / "ws", anns, cands, [])
    out, res = run(ws, ['sizes.generators=["ransac_pca"]'])
    assert ("a1|tight_pca_baseline", "size_absolute") not in res
    # Builtin priors cover the demo's categories and their synonyms (couch -> sofa).
    assert res[("s1|ransac_pca", "size_absolute")]["passed"] and res[("c1|ransac_pca", "size_absolute")]["passed"]
    n_builtin = len(builtin_prior_rows())
    assert out.summary["without_prior"] == 0 and out.summary["priors_by_origin"] == {"builtin": n_builtin}
    out, res = run(ws, ["priors.builtin=false"])
    assert out.summary["without_prior"] == 4 and res == {}


def test_user_prior_wins_over_llm_and_builtin(tmp_path):
    llm = prior("chair", (0.4, 0.6), (0.45, 0.6), (0.8, 1.0), origin="llm")
    user = prior("chair", (0.4, 0.6), (0.45, 0.6), (2.0, 4.0), origin="user")
    ws, _ = make_ws(tmp_path / "ws", [ann("a1", "chair")], [cand("a1", (0.5, 3.0, 0.55))], [])
    ws.write_part("size_priors", "llm.parquet", rows_to_table(SizePriorRow, [llm]))
    eff = effective_priors(ws, ws.config())
    chair = [r for r in eff.to_pylist() if r["category_id"] == "chair"]
    assert chair[0]["origin"] == "llm"  # llm beats builtin
    _, res = run(ws, [])
    assert not res[("a1|ransac_pca", "size_absolute")]["passed"]
    ws.write_part("size_priors", "user.parquet", rows_to_table(SizePriorRow, [user]))
    _, res = run(ws, [])
    assert res[("a1|ransac_pca", "size_absolute")]["passed"]


def test_part_schema_and_version(tmp_path):
    ws, sets = make_ws(tmp_path / "ws", [ann("a1", "chair")], [cand("a1", (0.5, 0.9, 0.55))], [CHAIR])
    run(ws, sets)
    part = ws.table_dir("filter_results") / PART
    ws.check_versions("filter_results", [part])
    t = pq.read_table(part)
    assert t.schema.names == arrow_schema(FilterResultRow).names
    assert t.cast(arrow_schema(FilterResultRow)).num_rows == 3  # DuckDB's types match the model's
    assert ws.read("filter_results").num_rows == 3


def test_empty_candidates(tmp_path):
    ws, sets = make_ws(tmp_path / "ws", [ann("a1", "chair")], [], [CHAIR])
    out, res = run(ws, sets)
    assert res == {} and out.rows == 0 and out.summary["candidates"] == 0


def test_engine_reruns_sizes_when_priors_change(tmp_path):
    ws, _ = make_ws(tmp_path / "ws", [ann("a1", "chair")], [cand("a1", (0.5, 3.0, 0.55))], [])
    plan = ["priors", "sizes"]
    rep = run_stages(ws, plan)
    assert rep.ok and [s.shards_run for s in rep.stages] == [1, 1]
    assert not ws.query("SELECT passed FROM filter_results WHERE filter = 'size_absolute'").to_pylist()[0]["passed"]
    assert [s.shards_run for s in run_stages(ws, plan).stages] == [0, 0]
    # A user import changes no config, yet must rerun sizes.
    f = tmp_path / "mine.csv"
    f.write_text("category_id,shortest_min,shortest_max,middle_min,middle_max,longest_min,longest_max,"
                 "is_flat,is_elongated,max_depth_width_ratio,size_class\n"
                 "chair,0.4,0.6,0.45,0.6,2.0,4.0,false,false,3,fixed\n")
    import_priors(ws, f)
    assert Planner(ws, ws.config()).shard_states("sizes") == {TABLE_SHARD: "stale"}
    rep = run_stages(ws, plan)
    # both read size_priors (priors reports the effective priors), so both redo their (cheap) work
    assert [s.shards_run for s in rep.stages] == [1, 1]
    assert ws.query("SELECT passed FROM filter_results WHERE filter = 'size_absolute'").to_pylist()[0]["passed"]
    assert [s.shards_run for s in run_stages(ws, plan).stages] == [0, 0]
    # A priors config change reruns both through the fingerprint.
    rep = run_stages(ws, plan, overrides=["priors.builtin=false"])
    assert [s.shards_run for s in rep.stages] == [1, 1]


def test_annotation_status_ignores_annotations_without_survivors(tmp_path):
    anns = [ann("a1", "chair"), ann("a2", "chair")]
    cands = [cand("a1", (0.5, 0.9, 0.55)), cand("a2", (0.5, 9.0, 0.55))]
    ws, sets = make_ws(tmp_path / "ws", anns, cands, [CHAIR])
    run(ws, sets)
    st = {r["annotation_id"]: r for r in ws.query("SELECT * FROM annotation_status").to_pylist()}
    assert st["a1"]["ignore3D"] == 0
    assert st["a2"]["ignore3D"] == 1 and "size_absolute" in st["a2"]["reasons"]
