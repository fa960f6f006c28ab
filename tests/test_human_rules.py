"""The human branch's rules (datagen.human.rules) on hand-made rows: gold (>= 2 of 5 failures discards),
screening (Filter 1 at 2/3 with no good_fit, Filter 2 at 5/7), reassignment until every task has an
accepted judgement; the append-only writers (one part per write, readable back, no partial part)."""

from __future__ import annotations

import datetime as dt
import multiprocessing as mp
import os
import signal

import pytest
from pydantic import ValidationError

from datagen.human import (
    HumanState,
    RuleError,
    answer_problem,
    append_assignments,
    append_judgements,
    gold_check,
    hash_token,
    new_id,
    new_token,
    read_state,
    screening_check,
)
from datagen.human.taskdir import TaskDir, leaks
from datagen.store import Workspace
from schemas.human import AssignmentRow, JudgementRow, TaskBatchRow, TaskRow

T0 = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
BAD = ("A", "unacceptable_3d")  # a gold answer that passes
FOOLED = ("A", "good_fit")  # a gold answer that fails


def _cands(n: int) -> list[dict]:
    return [{"letter": "ABCDE"[i], "candidate_id": f"cand-{i}", "generator": "g", "crop_png": "x.png",
             "view_pngs": ["a.png", "b.png", "c.png"]} for i in range(n)]


def task(tid: str, batch: str, pos: int, role: str, answer: str | None = None) -> dict:
    return {"task_id": tid, "batch_id": batch, "position": pos, "role": role, "split": "val", "image_id": "im",
            "annotation_id": None if role != "regular" else f"ann-{tid}", "category_id": "chair",
            "box_xyxy": [0, 0, 1, 1], "candidates": _cands(3), "answer_letter": answer, "overlay_png": "o.png",
            "seed": 0, "created_at": T0}


def batch(bid: str, kind: str, pos: int, n: int, n_gold: int) -> dict:
    return {"batch_id": bid, "kind": kind, "split": "val", "position": pos, "n_tasks": n, "n_gold": n_gold,
            "manifest": f"batches/{bid}.json", "tasks_dir": "/x", "seed": 0, "created_at": T0}


def judge(aid: str, tid: str, who: str, choice: str | None, quality: str, k: int = 0) -> dict:
    return {"judgement_id": f"j-{aid}-{tid}-{k}", "assignment_id": aid, "task_id": tid, "annotator_id": who,
            "choice": choice, "quality": quality, "submitted_at": T0 + dt.timedelta(seconds=k)}


def main_batch(bid: str, pos: int, n_regular: int = 3, n_gold: int = 5) -> tuple[dict, list[dict]]:
    ts = [task(f"{bid}r{i}", bid, i, "regular") for i in range(n_regular)]
    ts += [task(f"{bid}g{i}", bid, n_regular + i, "gold") for i in range(n_gold)]
    return batch(bid, "main", pos, len(ts), n_gold), ts


def screening_batch(bid: str = "s1") -> tuple[dict, list[dict]]:
    ts = [task(f"{bid}b{i}", bid, i, "screening_bad") for i in range(3)]
    ts += [task(f"{bid}k{i}", bid, 3 + i, "screening_best", answer="B") for i in range(7)]
    return batch(bid, "screening", 0, 10, 3), ts


def answer_main(aid: str, who: str, ts: list[dict], n_gold_failed: int) -> list[dict]:
    out, failed = [], 0
    for k, t in enumerate(ts):
        if t["role"] == "gold":
            ans = FOOLED if failed < n_gold_failed else BAD
            failed += ans is FOOLED
        else:
            ans = ("A", "good_fit")
        out.append(judge(aid, t["task_id"], who, *ans, k=k))
    return out


def answer_screening(aid: str, who: str, ts: list[dict], bad: list[tuple], n_best_right: int) -> list[dict]:
    out = []
    bads = [t for t in ts if t["role"] == "screening_bad"]
    bests = [t for t in ts if t["role"] == "screening_best"]
    for k, (t, ans) in enumerate(zip(bads, bad, strict=True)):
        out.append(judge(aid, t["task_id"], who, *ans, k=k))
    for k, t in enumerate(bests):
        out.append(judge(aid, t["task_id"], who, "B" if k < n_best_right else "C", "good_fit", k=10 + k))
    return out


@pytest.mark.parametrize("n_failed, discarded", [(0, False), (1, False), (2, True), (3, True), (5, True)])
def test_gold_rule_discards_at_two_of_five(n_failed, discarded):
    b, ts = main_batch("b1", 0)
    g = gold_check(answer_main("a1", "ann", ts, n_failed), {t["task_id"]: t for t in ts})
    assert (g.n_gold, g.n_failed, g.discarded) == (5, n_failed, discarded)
    assert g.reason == (f"gold_failed:{n_failed}/5" if discarded else None)


def test_gold_passes_on_unacceptable_2d_and_on_no_choice():
    b, ts = main_batch("b1", 0, n_regular=0, n_gold=3)
    tasks = {t["task_id"]: t for t in ts}
    js = [judge("a", ts[0]["task_id"], "x", "A", "unacceptable_2d"),
          judge("a", ts[1]["task_id"], "x", None, "acceptable"),  # none acceptable flags it
          judge("a", ts[2]["task_id"], "x", "B", "acceptable")]  # accepted a known-bad box: failed
    assert gold_check(js, tasks).n_failed == 1


# Filter 1 answers of the three known-bad tasks
F1_PASS_3 = [("A", "unacceptable_3d"), (None, "unacceptable_2d"), ("C", "unacceptable_2d")]
F1_PASS_2 = [("A", "unacceptable_3d"), (None, "acceptable"), ("C", "acceptable")]  # 2/3, third only acceptable
F1_FAIL_1 = [("A", "unacceptable_3d"), ("B", "acceptable"), ("C", "acceptable")]  # 1/3
F1_FAIL_GOODFIT = [("A", "unacceptable_3d"), ("B", "unacceptable_2d"), ("C", "good_fit")]  # 2/3 but a good_fit


@pytest.mark.parametrize("bad, n_best, qualified, f1, f2", [
    (F1_PASS_3, 7, True, True, True),
    (F1_PASS_2, 5, True, True, True),  # both edges: 2/3 and 5/7
    (F1_PASS_2, 4, False, True, False),  # 4/7
    (F1_FAIL_1, 7, False, False, True),  # 1/3
    (F1_FAIL_GOODFIT, 7, False, False, True),  # a known-bad task rated good_fit
    (F1_FAIL_1, 4, False, False, False),
])
def test_screening_filters(bad, n_best, qualified, f1, f2):
    b, ts = screening_batch()
    s = screening_check(answer_screening("a", "x", ts, bad, n_best), {t["task_id"]: t for t in ts})
    assert (s.filter1, s.filter2, s.qualified) == (f1, f2, qualified)
    assert s.n_best_correct == n_best and s.n_best == 7 and s.n_bad == 3
    assert (s.reason is None) == qualified


def test_batch_level_helpers_match_the_checks():
    from datagen.human import batch_discarded, screening_passed

    b, ts = main_batch("b1", 0)
    assert not batch_discarded(ts, answer_main("a", "x", ts, 1))
    assert batch_discarded(ts, answer_main("a", "x", ts, 2))
    sb, st = screening_batch()
    assert screening_passed(st, answer_screening("a", "x", st, F1_PASS_2, 5))
    assert not screening_passed(st, answer_screening("a", "x", st, F1_FAIL_GOODFIT, 7))
    # answers to tasks of another batch are left out
    assert screening_passed(st, answer_screening("a", "x", st, F1_PASS_3, 7) + answer_main("a", "x", ts, 5))


def test_answer_validation():
    t = task("t1", "b", 0, "regular")
    assert answer_problem(t, "A", "good_fit") is None
    assert answer_problem(t, None, "unacceptable_3d") is None
    assert "not a letter" in answer_problem(t, "D", "good_fit")  # three candidates: A-C
    assert "quality" in answer_problem(t, "A", "great")


def _assign(aid: str, bid: str, who: str, state: str = "active", t: int = 0, expires: int | None = None) -> dict:
    return {"assignment_id": aid, "batch_id": bid, "annotator_id": who, "state": state, "token_hash": None,
            "created_at": T0, "updated_at": T0 + dt.timedelta(seconds=t),
            "expires_at": None if expires is None else T0 + dt.timedelta(seconds=expires)}


def test_reassignment_until_every_task_accepted():
    b1, t1 = main_batch("b1", 0)
    b2, t2 = main_batch("b2", 1)
    st = HumanState.from_rows(t1 + t2, [b1, b2])
    now = T0 + dt.timedelta(hours=1)
    assert not st.screening_required()
    assert st.next_batch("alice", now).batch_id == "b1"
    st.add_assignment(_assign("a1", "b1", "alice"))
    # alice resumes her open assignment; bob does not get the batch alice holds
    assert st.next_batch("alice", now).assignment_id == "a1"
    assert st.next_batch("bob", now).batch_id == "b2"
    for j in answer_main("a1", "alice", t1, n_gold_failed=2):
        st.add_judgement(j)
    assert st.review("a1").verdict == "discarded"
    # b1 is back in the pool, but not for alice, who failed it
    assert st.next_batch("alice", now).batch_id == "b2"
    assert st.next_batch("bob", now).batch_id == "b1"
    st.add_assignment(_assign("a2", "b1", "bob"))
    for j in answer_main("a2", "bob", t1, n_gold_failed=1):
        st.add_judgement(j)
    assert st.review("a2").verdict == "accepted"
    st.add_assignment(_assign("a3", "b2", "alice"))
    assert st.next_batch("bob", now).reason == "none_open"  # b2 held by alice
    for j in answer_main("a3", "alice", t2, n_gold_failed=0):
        st.add_judgement(j)
    assert st.open_tasks() == []
    assert st.next_batch("carol", now).reason == "all_done"
    acc = st.accepted_judgements()
    assert sorted(j["task_id"] for j in acc) == sorted(t["task_id"] for t in t1 + t2 if t["role"] == "regular")
    assert {j["assignment_id"] for j in acc} == {"a2", "a3"}


def test_expired_assignment_returns_its_batch():
    b1, t1 = main_batch("b1", 0)
    st = HumanState.from_rows(t1, [b1], [_assign("a1", "b1", "alice", expires=60)])
    assert st.next_batch("bob", T0 + dt.timedelta(seconds=30)).reason == "none_open"
    assert st.next_batch("bob", T0 + dt.timedelta(seconds=61)).batch_id == "b1"
    # a released assignment frees it too (a later row of the same assignment)
    st2 = HumanState.from_rows(t1, [b1], [_assign("a1", "b1", "alice"), _assign("a1", "b1", "alice", "released", 5)])
    assert st2.next_batch("bob", T0 + dt.timedelta(seconds=30)).batch_id == "b1"


def test_screening_gates_main_batches():
    sb, st_ = screening_batch()
    b1, t1 = main_batch("b1", 0)
    st = HumanState.from_rows(st_ + t1, [sb, b1])
    now = T0 + dt.timedelta(hours=1)
    assert st.next_batch("pass", now).batch_id == "s1"
    for j in answer_screening("sp", "pass", st_, F1_PASS_2, 5):
        st.add_judgement(j)
    for j in answer_screening("sf", "fail", st_, F1_PASS_2, 4):
        st.add_judgement(j)
    assert st.annotator_status("pass") == "qualified"
    assert st.annotator_status("fail") == "not_qualified"
    assert st.next_batch("fail", now).reason == "not_qualified"
    assert st.next_batch("pass", now).batch_id == "b1"
    # an unscreened annotator's main batch (a file from another tool) is not accepted
    for j in answer_main("m1", "nobody", t1, 0):
        st.add_judgement(j)
    assert st.review("m1").verdict == "accepted"  # the gold rule alone passes it
    final = {r.assignment_id: r for r in st.final_reviews()}
    assert (final["m1"].verdict, final["m1"].reason) == ("discarded", "not_qualified")
    assert st.open_tasks()  # so its tasks stay open


def test_first_judgement_counts_and_foreign_task_refused():
    b1, t1 = main_batch("b1", 0)
    b2, t2 = main_batch("b2", 1)
    st = HumanState.from_rows(t1 + t2, [b1, b2], [_assign("a1", "b1", "alice")])
    first = st.add_judgement(judge("a1", t1[0]["task_id"], "alice", "A", "good_fit", k=1))
    again = st.add_judgement(judge("a1", t1[0]["task_id"], "alice", "B", "acceptable", k=2))
    assert again is first
    with pytest.raises(RuleError, match="is in batch b2"):
        st.add_judgement(judge("a1", t2[0]["task_id"], "alice", "A", "good_fit"))
    with pytest.raises(RuleError, match="unknown task_id"):
        st.add_judgement(judge("a1", "nope", "alice", "A", "good_fit"))
    with pytest.raises(RuleError, match="not assignment a1's"):
        st.add_judgement(judge("a1", t1[1]["task_id"], "mallory", "A", "good_fit"))


def test_writers_append_parts_and_read_back(tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    b1, t1 = main_batch("b1", 0)
    from datagen.human import append_rows
    append_rows(ws, "task_batches", [TaskBatchRow.model_validate(b1)], writer="build")
    append_rows(ws, "tasks", [TaskRow.model_validate(t) for t in t1], writer="build")
    tok = new_token()
    assert len(tok) >= 40 and hash_token(tok) != tok and len(hash_token(tok)) == 64
    aid = new_id("a")
    append_assignments(ws, [AssignmentRow(assignment_id=aid, batch_id="b1", annotator_id="alice", state="active",
                                          token_hash=hash_token(tok), created_at=T0, updated_at=T0,
                                          external_ids={"STUDY_ID": "s"})])
    for _k, j in enumerate(answer_main(aid, "alice", t1, 0)):
        append_judgements(ws, [JudgementRow(judgement_id=new_id("j"), **{x: j[x] for x in (
            "assignment_id", "task_id", "annotator_id", "choice", "quality", "submitted_at")})])
    parts = ws.parts("judgements")
    assert len(parts) == len(t1) and all(p.name.startswith("app-") for p in parts)
    assert not list(ws.tmp_dir.glob("*.parquet"))
    st = read_state(ws)
    assert st.review(aid).verdict == "accepted"
    assert st.assignments[aid]["external_ids"] == {"STUDY_ID": "s"}
    with pytest.raises(ValidationError):
        append_judgements(ws, [{"judgement_id": "x", "assignment_id": aid, "task_id": "t", "annotator_id": "a",
                                "choice": "F", "quality": "good_fit", "submitted_at": T0}])
    with pytest.raises(ValueError, match="writer"):
        append_judgements(ws, [], writer="../x")
    assert len(ws.parts("judgements")) == len(t1)


def _write_forever(root: str, ready) -> None:
    ws = Workspace(root)
    k = 0
    while True:
        append_judgements(ws, [judge("a1", f"t{k}", "alice", "A", "good_fit", k)], fsync=False)
        k += 1
        if k == 20:
            ready.set()


def test_kill9_leaves_only_whole_parts(tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    ctx = mp.get_context("fork")
    ready = ctx.Event()
    p = ctx.Process(target=_write_forever, args=(str(ws.root), ready))
    p.start()
    assert ready.wait(60)
    os.kill(p.pid, signal.SIGKILL)
    p.join()
    rows = ws.read("judgements").to_pylist()  # every visible part decodes
    assert len(rows) >= 20 and len(rows) == len(ws.parts("judgements"))
    assert sorted(int(r["task_id"][1:]) for r in rows) == list(range(len(rows)))


def test_taskdir_manifest_has_no_answer(tmp_path):
    import numpy as np
    d = TaskDir(tmp_path / "dir")
    img = np.zeros((8, 8, 3), np.uint8)
    rel = d.write_png(img)
    assert d.write_png(img.copy()) == rel and (d.root / rel).exists()
    b1, t1 = main_batch("b1", 0)
    for t in t1:
        t["candidates"][0]["generator"] = "ransac_pca"
    d.write_manifest(b1, t1, {"chair": "chair"})
    d.write_index()
    m = d.read_manifest("b1")
    assert [t["task_id"] for t in m["tasks"]] == [t["task_id"] for t in t1]
    assert m["tasks"][0]["letters"] == ["A", "B", "C"] and len(m["tasks"][0]["candidates"][0]["views"]) == 3
    assert leaks(d.root, extra=["ransac_pca", "cand-", "ann-"]) == []
    (d.root / "batches" / "oops.json").write_text('{"gold": true}')
    assert leaks(d.root)
