"""Simulated annotators against the human branch's rules, end to end through the CLI: 20 main batches of
50 + 5 over five generators and one screening batch (task rows written directly: no rendering), judgements
as JSONL (tests/simulate_annotators.py), `datagen tasks ingest FILE`, `datagen stats --validation`.

Done when (issue 18): exactly the batches with >= 2/5 gold failures are discarded, reassignment completes
every task, screening qualifies exactly the annotators meeting both filters (2/3 and 5/7 included, 1/3,
2/3 with a good_fit and 4/7 not), and the validation statistics recover the simulated per-generator
rejection rates within 2 points.
"""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from datagen.cli import app
from datagen.human import append_rows, read_rows
from datagen.store import Workspace
from tests.simulate_annotators import DEFAULT_ANNOTATORS, PAPER_REJECTION, simulate

GENERATORS = sorted(PAPER_REJECTION)
T0 = dt.datetime(2026, 2, 1, tzinfo=dt.UTC)
runner = CliRunner()


def _task(tid: str, bid: str, pos: int, role: str, gens: list[str], ann: str | None, answer: str | None = None):
    cands = [{"letter": "ABCDE"[i], "candidate_id": None if ann is None else f"{ann}|{g}",
              "generator": g if ann is not None else "perturbed", "origin": "candidate" if ann else "perturbed",
              "crop_png": "images/x.png", "view_pngs": ["images/a.png", "images/b.png", "images/c.png"]}
             for i, g in enumerate(gens)]
    return {"task_id": tid, "batch_id": bid, "position": pos, "role": role, "split": "human_pool",
            "image_id": f"img{pos}", "annotation_id": ann, "category_id": "chair", "box_xyxy": [0, 0, 10, 10],
            "candidates": cands, "answer_letter": answer, "overlay_png": "images/o.png", "seed": 0, "created_at": T0}


def _batch(bid: str, kind: str, pos: int, n: int, n_gold: int) -> dict:
    return {"batch_id": bid, "kind": kind, "split": "human_pool" if kind == "main" else "screening",
            "position": pos, "n_tasks": n, "n_gold": n_gold, "manifest": f"batches/{bid}.json", "tasks_dir": "/d",
            "seed": 0, "created_at": T0}


@pytest.fixture(scope="module")
def human_ws(tmp_path_factory):
    ws = Workspace.init(tmp_path_factory.mktemp("human") / "ws")
    rng = np.random.default_rng(3)
    tasks, batches = [], []
    for b in range(20):
        bid = f"b{b:012d}"
        ts = []
        for i in range(50):
            k = int(rng.integers(2, 6))
            gens = [GENERATORS[j] for j in rng.choice(5, k, replace=False)]
            ts.append(_task(f"t{b:03d}{i:013d}", bid, 0, "regular", gens, f"synth:{b}-{i}"))
        ts += [_task(f"t{b:03d}g{i:012d}", bid, 0, "gold", ["x"] * 3, None) for i in range(5)]
        for pos, j in enumerate(rng.permutation(len(ts))):
            ts[j]["position"] = pos
        tasks += ts
        batches.append(_batch(bid, "main", b + 1, len(ts), 5))
    sid = "s000000000001"
    st = [_task(f"ts{i:015d}", sid, i, "screening_bad", ["x"] * 3, None) for i in range(3)]
    st += [_task(f"tk{i:015d}", sid, 3 + i, "screening_best", ["x"] * 3, None, answer="ABC"[i % 3]) for i in range(7)]
    tasks += st
    batches.append(_batch(sid, "screening", 0, 10, 3))
    append_rows(ws, "tasks", tasks, writer="build")
    append_rows(ws, "task_batches", batches, writer="build")
    return ws


def test_simulated_annotators_end_to_end(human_ws, tmp_path):
    ws = human_ws
    sim = simulate(ws)
    assert sim.open_tasks == []  # reassignment completed every task
    f = sim.write_jsonl(tmp_path / "study.jsonl")
    r = runner.invoke(app, ["tasks", "ingest", "-w", str(ws.root), str(f)])
    assert r.exit_code == 0, r.output

    reviews = {x["assignment_id"]: x for x in read_rows(ws, "batch_reviews")}
    assert {a: x["verdict"] for a, x in reviews.items()} == sim.expected
    discarded = {a for a, x in reviews.items() if x["verdict"] == "discarded"}
    assert discarded == {a for a, k in sim.gold_failed.items() if k >= 2}
    assert any(k == 1 for k in sim.gold_failed.values())  # the 1/5 edge was exercised and accepted
    assert all(reviews[a]["reason"] == f"gold_failed:{sim.gold_failed[a]}/5" for a in discarded)

    qualified = {x["annotator_id"] for x in reviews.values() if x["verdict"] == "qualified"}
    assert qualified == {a.annotator_id for a in DEFAULT_ANNOTATORS if a.qualifies()}
    assert qualified == {"careful", "edge_ok", "sloppy", "mixed"}

    # every regular task has exactly one accepted judgement, now a human selection
    sel = read_rows(ws, "selections_human")
    assert len(sel) == 1000 and len({s["annotation_id"] for s in sel}) == 1000
    assert {s["method"] for s in sel} == {"human"}
    accepted_assignments = {a for a, x in reviews.items() if x["verdict"] == "accepted"}
    by_judgement = {j["judgement_id"]: j for j in sim.judgements}
    assert {by_judgement[s["judgement_id"]]["assignment_id"] for s in sel} <= accepted_assignments

    # judgements read from the file carry the verdict of their batch
    js = read_rows(ws, "judgements")
    assert len(js) == len(sim.judgements)
    for j in js:
        a = j["assignment_id"]
        assert j["discarded"] == (sim.expected[a] in ("discarded", "not_qualified")), a
        assert j["origin"] == "file:study.jsonl"

    r = runner.invoke(app, ["stats", "-w", str(ws.root), "--validation", "--json"])
    assert r.exit_code == 0, r.output
    v = json.loads(r.stdout)
    got = {g["generator"]: g for g in v["generators"]}
    realised = sim.realised_rejection()
    assert set(got) == set(GENERATORS)
    for g in GENERATORS:
        assert got[g]["rejection_rate"] == pytest.approx(realised[g], abs=1e-12)
        assert abs(got[g]["rejection_rate"] - PAPER_REJECTION[g]) <= 0.02, (g, got[g])
        assert got[g]["n"] == len(sim.chosen[g])
    passes = {(p["kind"], p["split"]): p for p in v["batch_pass_rates"]}
    assert passes[("main", "human_pool")]["passed"] == 20
    assert passes[("main", "human_pool")]["reviewed"] == 20 + len(discarded)
    assert passes[("screening", "screening")]["passed"] == 4
    assert v["score_bins"] == []  # no candidate_scores in this workspace

    # the same file again adds nothing
    r = runner.invoke(app, ["tasks", "ingest", "-w", str(ws.root), str(f)])
    assert r.exit_code == 0, r.output
    assert len(read_rows(ws, "judgements")) == len(sim.judgements)
    assert len(read_rows(ws, "selections_human")) == 1000


def test_bad_lines_are_recorded_and_skipped(human_ws, tmp_path):
    ws = human_ws
    t = next(x for x in read_rows(ws, "tasks") if x["role"] == "regular" and len(x["candidates"]) < 5)
    past = "ABCDE"[len(t["candidates"])]
    ok = {"assignment_id": "ax", "task_id": t["task_id"], "annotator_id": "z", "choice": "A",
          "quality": "good_fit", "submitted_at": "2026-02-02T10:00:00+00:00"}
    lines = ["not json", json.dumps({**ok, "quality": "great"}), json.dumps({**ok, "choice": past}),
             json.dumps({**ok, "task_id": "tnope"}), json.dumps({k: v for k, v in ok.items() if k != "choice"}),
             json.dumps({**ok, "extra": 1})]
    f = tmp_path / "bad.jsonl"
    f.write_text("\n".join(lines) + "\n")
    from datagen.human.ingest import read_judgement_files

    rep = read_judgement_files(ws, [f])
    assert rep.added == 0
    kinds = [e.kind for e in rep.errors]
    assert kinds == ["bad_json", "bad_value", "bad_answer", "unknown_task", "missing_field", "unknown_field"]
    assert all(str(f) in e.message and e.key.startswith("bad.jsonl:") for e in rep.errors)
    assert "not a letter" in rep.errors[2].message
    errs = ws.query("SELECT key, kind FROM errors WHERE stage = 'tasks_ingest'").to_pylist()
    assert {e["key"] for e in errs} >= {f"bad.jsonl:{i}" for i in range(1, 7)}
