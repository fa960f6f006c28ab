"""`datagen tasks build` / `build-screening` / `ingest` on a processed synthetic workspace (a copy of the
session's masks workspace): batches of --batch-size + --gold, one task per annotation with a candidate
after cap, rendered images for every letter, manifests without gold flag, generator or answer; gold boxes
clearly wrong; screening 3 + 7; judgements of simulated annotators become human selections and ignore3D
reasons; sample refuses to redraw a split with tasks."""

from __future__ import annotations

import json
import math
import shutil
from collections import Counter, defaultdict

import pytest
from typer.testing import CliRunner

from datagen.cli import app
from datagen.human import leaks, read_rows
from datagen.human.build import GOLD_MAX_IOU
from datagen.prerequisites import pending_stages
from datagen.store import Workspace
from tests.simulate_annotators import simulate

runner = CliRunner()
SPLITS = "val,test,human_pool"


def cli(*args: str):
    r = runner.invoke(app, list(args))
    return r


@pytest.fixture(scope="module")
def built(workspaces, tmp_path_factory):
    root = tmp_path_factory.mktemp("tasks")
    shutil.copytree(workspaces["masks"].root, root / "ws")
    ws = Workspace.open(root / "ws")
    r = cli("sample", "-w", str(ws.root), "--split", "human_pool", "--set", "sample.human_pool_images=100")
    assert r.exit_code == 0, r.output
    out = root / "dir"
    r = cli("tasks", "build", "-w", str(ws.root), "--out", str(out), "--images-from", SPLITS, "--batch-size", "10",
            "--gold", "2", "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    r = cli("tasks", "build-screening", "-w", str(ws.root), "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    return ws, out, rep


def test_batches_and_tasks(built):
    ws, out, rep = built
    batches = sorted(read_rows(ws, "task_batches"), key=lambda b: b["position"])
    main = [b for b in batches if b["kind"] == "main"]
    assert len(main) == len(rep["batches"]) >= 2
    assert all(b["n_gold"] == 2 for b in main)
    # batches never mix splits; within a split every batch is full (10 + 2) but the last
    assert {b["split"] for b in main} == set(SPLITS.split(","))
    for sp in SPLITS.split(","):
        sizes = [b["n_tasks"] for b in main if b["split"] == sp]
        assert sizes[:-1] == [12] * (len(sizes) - 1) and 3 <= sizes[-1] <= 12, (sp, sizes)
    tasks = read_rows(ws, "tasks")
    by_batch = {b["batch_id"]: b["split"] for b in main}
    assert all(t["split"] == by_batch[t["batch_id"]] for t in tasks if t["role"] in ("regular", "gold"))
    regular = [t for t in tasks if t["role"] == "regular"]
    # one task per annotation of the splits with a candidate after cap (all filters passed)
    expect = {r["annotation_id"] for r in ws.query(f"""
        SELECT DISTINCT c.annotation_id FROM final_candidates c JOIN objects o USING (annotation_id)
        JOIN splits s ON s.image_id = o.image_id
        WHERE list_contains({SPLITS.split(',')}, s.split) AND c.generator <> 'tight_pca_baseline'
          AND c.candidate_id NOT IN (SELECT candidate_id FROM filter_results WHERE candidate_id IS NOT NULL
                                     AND NOT passed)""").to_pylist()}
    assert sorted(t["annotation_id"] for t in regular) == sorted(expect)
    assert rep["tasks"] == len(regular)
    survivors = {r["candidate_id"]: r["generator"] for r in ws.query(
        "SELECT candidate_id, generator FROM final_candidates").to_pylist()}
    for t in regular:
        assert 1 <= len(t["candidates"]) <= 5
        assert [c["letter"] for c in t["candidates"]] == list("ABCDE"[: len(t["candidates"])])
        assert all(survivors[c["candidate_id"]] == c["generator"] for c in t["candidates"])
    # one image's annotations stay together where they can
    spans = defaultdict(set)
    for t in regular:
        spans[t["image_id"]].add(t["batch_id"])
    n_per = Counter(t["image_id"] for t in regular)
    assert all(len(spans[i]) <= math.ceil(n_per[i] / 10) + 1 for i in spans)
    assert sum(len(spans[i]) > math.ceil(n_per[i] / 10) for i in spans) <= len(main)
    # letters shuffled: a generator is not tied to one letter
    by_gen = defaultdict(set)
    for t in regular:
        for c in t["candidates"]:
            by_gen[c["generator"]].add(c["letter"])
    assert max(len(v) for v in by_gen.values()) >= 2
    # gold tasks: only perturbed boxes, clearly wrong against the ground truth they came from
    gold = [t for t in tasks if t["role"] == "gold"]
    assert len(gold) == 2 * len(main)
    assert all(c["origin"] == "perturbed" and c["candidate_id"] is None for t in gold for c in t["candidates"])
    assert all(c["iou3d_gt"] is not None and c["iou3d_gt"] < GOLD_MAX_IOU for t in gold for c in t["candidates"])
    # a second build adds nothing and says why
    r = cli("tasks", "build", "-w", str(ws.root), "--out", str(out), "--images-from", SPLITS)
    assert r.exit_code != 0 and "already has a task" in r.output


def test_dir_holds_images_and_no_answer(built):
    ws, out, _ = built
    index = json.loads((out / "index.json").read_text())
    assert [b["kind"] for b in index["batches"]][0] == "screening"
    tasks = {t["task_id"]: t for t in read_rows(ws, "tasks")}
    n_files = 0
    for b in index["batches"]:
        m = json.loads((out / b["manifest"]).read_text())
        assert len(m["tasks"]) == b["n_tasks"]
        for mt in m["tasks"]:
            t = tasks[mt["task_id"]]
            assert mt["letters"] == [c["letter"] for c in t["candidates"]]
            urls = [mt["image"]] + [u for c in mt["candidates"] for u in [c["crop"], *c["views"]]]
            assert all((out / u).is_file() for u in urls)
            assert all(len(c["views"]) == 3 for c in mt["candidates"])
            n_files += len(urls)
    assert n_files > 0
    secrets = [r["generator"] for r in ws.query("SELECT DISTINCT generator FROM final_candidates").to_pylist()]
    secrets += [c["candidate_id"] for t in tasks.values() for c in t["candidates"] if c["candidate_id"]]
    secrets += [t["annotation_id"] for t in tasks.values() if t["annotation_id"]]
    assert leaks(out, extra=secrets) == []


def test_screening_batch(built):
    ws, _, _ = built
    s = [b for b in read_rows(ws, "task_batches") if b["kind"] == "screening"]
    assert len(s) == 1 and s[0]["n_tasks"] == 10
    ts = [t for t in read_rows(ws, "tasks") if t["batch_id"] == s[0]["batch_id"]]
    roles = Counter(t["role"] for t in ts)
    assert roles == {"screening_bad": 3, "screening_best": 7}
    for t in ts:
        ious = [c["iou3d_gt"] for c in t["candidates"]]
        if t["role"] == "screening_bad":
            assert max(ious) < 0.3
        else:
            best = "ABCDE".index(t["answer_letter"])
            assert ious[best] >= 0.7 and all(x < 0.3 for i, x in enumerate(ious) if i != best)


def test_ingest_makes_human_selections_and_keeps_tasked_splits(built, tmp_path):
    ws, _, _ = built
    before = {r["image_id"]: r["split"] for r in read_rows(ws, "splits")}
    sim = simulate(ws)
    assert sim.open_tasks == []
    f = sim.write_jsonl(tmp_path / "j.jsonl")
    r = cli("tasks", "ingest", "-w", str(ws.root), str(f))
    assert r.exit_code == 0, r.output
    sel = read_rows(ws, "selections_human")
    assert len(sel) == sum(1 for t in read_rows(ws, "tasks") if t["role"] == "regular")
    st = {r["annotation_id"]: r for r in ws.query("SELECT * FROM annotation_status").to_pylist()}
    for s in sel:
        a = st[s["annotation_id"]]
        assert a["selection_method"] == "human"
        assert a["selected_candidate_id"] == s["candidate_id"]
        if s["quality"] == "unacceptable_3d":
            assert a["ignore3D"] == 1 and "human:unacceptable_3d" in a["reasons"]
    assert any(s["quality"] == "unacceptable_3d" for s in sel)
    # ingestion is a recorded stage run: what reads the selection is stale now
    assert "sample" in {p.stage for p in pending_stages(ws, ["sample"])}
    # sample: refuses to redraw a split with tasks, and the stage keeps it
    r = cli("sample", "-w", str(ws.root), "--split", "val")
    assert r.exit_code != 0 and "never redraws" in r.output
    r = cli("run", "-w", str(ws.root), "--stage", "sample")
    assert r.exit_code == 0, r.output
    after = {r["image_id"]: r["split"] for r in read_rows(ws, "splits")}
    assert after == before


def test_export_carries_provenance_and_training_filters_on_it(built, tmp_path):
    """After ingestion (previous test): each exported annotation says how its box was chosen, the human
    quality, the score total and the ignore reasons (JSON and Parquet); human_pool images are train;
    training/ keeps only the human-verified boxes as targets when asked."""
    import pyarrow.parquet as pq

    from training.dataset import SELECTION_METHODS, Omni3DExportDataset

    ws, _, _ = built
    sel = {s["annotation_id"]: s for s in read_rows(ws, "selections_human")}
    assert sel, "test_ingest_makes_human_selections_and_keeps_tasked_splits runs first"
    r = cli("export", "-w", str(ws.root), "--split", "all", "--out", str(tmp_path / "e"), "--no-depth")
    assert r.exit_code == 0, r.output
    anns = json.loads((tmp_path / "e" / "all.json").read_text())["annotations"]
    methods = Counter(a["selection_method"] for a in anns)
    assert methods["human"] == len(sel) and methods["policy"] > 0
    for a in anns:
        assert a["score_total"] == -1  # no scorer ran in this workspace
        s = sel.get(a["datagen_id"])
        if s is None:
            assert a["human_quality"] is None
            continue
        assert a["selection_method"] == "human" and a["human_quality"] == s["quality"]
        if s["quality"].startswith("unacceptable"):
            assert a["ignore3D"] == 1 and f"human:{s['quality']}" in a["ignore_reasons"]
    r = cli("export", "-w", str(ws.root), "--split", "all", "--out", str(tmp_path / "p"), "--format", "parquet",
            "--no-depth")
    assert r.exit_code == 0, r.output
    t = pq.read_table(tmp_path / "p" / "all" / "annotations.parquet")
    assert Counter(t["selection_method"].to_pylist()) == methods
    assert t["score_total"].to_pylist() == [-1] * len(anns)
    # human_pool images are train images (train_human once judged), never val/test
    pool = {r["image_id"] for r in read_rows(ws, "splits") if r["split"] == "human_pool"}
    assert pool
    r = cli("export", "-w", str(ws.root), "--split", "train_human", "--out", str(tmp_path / "th"), "--no-depth")
    assert r.exit_code == 0, r.output
    th = json.loads((tmp_path / "th" / "train_human.json").read_text())
    assert pool <= {im["datagen_id"] for im in th["images"]}
    # training/: human-verified boxes only
    ds_all = Omni3DExportDataset(tmp_path / "e", "all", load_depth=False)
    ds_h = Omni3DExportDataset(tmp_path / "e", "all", load_depth=False, selection_methods=("human",))
    human = ds_all.ann_method == SELECTION_METHODS.index("human")
    assert human.sum() == len(sel)
    assert not ds_h.ann_valid3d[~human].any()
    assert (ds_h.ann_valid3d == (ds_all.ann_valid3d & human)).all() and ds_h.ann_valid3d.any()
    item = ds_h[0]
    assert item["selection_method"].shape == item["category_ids"].shape
    with pytest.raises(ValueError, match="unknown selection methods"):
        Omni3DExportDataset(tmp_path / "e", "all", load_depth=False, selection_methods=("humans",))


def test_default_batches_are_50_plus_5_and_keep_images_together():
    """The paper's batch: 50 regular tasks + 5 gold (the [tasks] defaults); packing keeps every batch full
    but the last, and an image's annotations in one batch whenever they fit in the room left."""
    import numpy as np

    from datagen.human.build import TasksConfig, _pack

    cfg = TasksConfig()
    assert (cfg.batch_size, cfg.gold, cfg.gold_fail_limit, cfg.screening_bad, cfg.screening_best) == (50, 5, 2, 3, 7)
    rng = np.random.default_rng(0)
    images = [(f"img{i}", [f"a{i}-{k}" for k in range(int(rng.integers(1, 13)))]) for i in range(40)]
    bins = _pack(images, cfg.batch_size)
    n = sum(len(a) for _, a in images)
    assert [len(b) for b in bins] == [50] * (n // 50) + ([n % 50] if n % 50 else [])
    assert sorted(x for b in bins for x in b) == sorted(x for _, a in images for x in a)
    where = {x: i for i, b in enumerate(bins) for x in b}
    split = [i for i, a in images if len({where[x] for x in a}) > 1]
    assert all(len({where[x] for x in a}) <= 2 for _, a in images)
    assert len(split) <= len(bins)  # at most one image split per batch boundary
