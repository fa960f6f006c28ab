"""The annotation app in-process (Starlette's TestClient, a controllable clock): expiry and completion make an
assignment read-only, the gold rule returns a discarded batch to the pool, admin pages, escaping, config,
and a tasks DIR the app refuses."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import logging
import subprocess
import sys

import httpx
import pytest

pytest.importorskip("fastapi", reason="the annotation extra (fastapi, uvicorn) is not installed")

from fastapi.testclient import TestClient  # noqa: E402

from annotation_ui.app import _page, create_app  # noqa: E402
from annotation_ui.tasks_dir import TasksDirError, load_tasks_dir  # noqa: E402
from datagen.config import ConfigError  # noqa: E402
from datagen.store import Workspace  # noqa: E402
from tests.annotation_fixtures import REPO, bad_answer, build_study, good_answer  # noqa: E402

ADMIN = "admin-token-0123456789"


class Clock:
    def __init__(self):
        self.now = dt.datetime(2026, 1, 1, 12, tzinfo=dt.UTC)

    def __call__(self) -> dt.datetime:
        return self.now


def _start(c: TestClient, pid: str) -> str | None:
    r = c.get("/start", params={"PROLIFIC_PID": pid}, follow_redirects=False)
    return r.headers["location"].rsplit("/", 1)[1] if r.status_code == 302 else None


def _answer_all(c: TestClient, token: str, truth: dict, answer=good_answer) -> None:
    i = 0
    while True:
        t = c.get(f"/api/a/{token}/tasks/{i}").json()
        r = c.post(f"/api/a/{token}/tasks/{i}", json=answer(truth[t["task_id"]]))
        assert r.status_code == 200, r.text
        if r.json()["done"]:
            return
        i += 1


def test_an_expired_assignment_is_read_only_and_its_batch_returns_to_the_pool(tmp_path):
    fx = build_study(tmp_path, main_batches=1, screening=False)
    clock = Clock()
    app = create_app(fx.ws, fx.tasks_dir, overrides=["annotation.expiry_minutes=30"], clock=clock)
    with TestClient(app) as a, TestClient(app) as b:
        ta = _start(a, "exp-a")
        assert a.post(f"/api/a/{ta}/tasks/0", json={"choice": None, "quality": "acceptable"}).status_code == 200
        assert _start(b, "exp-b") is None  # the only batch is open for exp-a
        clock.now += dt.timedelta(minutes=31)
        r = a.post(f"/api/a/{ta}/tasks/1", json={"choice": None, "quality": "acceptable"})
        assert r.status_code == 409 and "expired" in r.json()["detail"]
        assert a.get(f"/api/a/{ta}/tasks/1").json()["read_only"] is True
        assert "closed" in a.get(f"/a/{ta}").text
        assert a.post(f"/api/a/{ta}/tasks/0", json={"choice": None, "quality": "acceptable"}).json()["duplicate"]
        tb = _start(b, "exp-b")
        assert tb is not None and tb != ta  # the batch went back to the pool
    rows = Workspace(fx.ws).read("judgements").to_pylist()
    assert [(r["annotator_id"], r["task_id"]) for r in rows] == [("exp-a", fx.batches["main-0000"]["task_ids"][0])]


def test_a_completed_assignment_is_read_only_and_the_gold_rule_applies_live(tmp_path):
    fx = build_study(tmp_path, main_batches=1, main_tasks=6, main_gold=2, screening=False)
    app = create_app(fx.ws, fx.tasks_dir, overrides=[f"annotation.admin_token={ADMIN}"])
    with TestClient(app) as a, TestClient(app) as b, TestClient(app) as admin:
        ta = _start(a, "careless")
        _answer_all(a, ta, fx.truth, answer=bad_answer)  # fails both gold tasks: the batch is discarded
        assert a.get(f"/a/{ta}", follow_redirects=False).headers["location"] == f"/a/{ta}/done"
        r = a.post(f"/api/a/{ta}/tasks/0", json={"choice": None, "quality": "unacceptable_2d"})
        assert r.status_code == 200 and r.json()["duplicate"] and r.json()["quality"] == "good_fit"
        assert _start(a, "careless") is None  # never the same batch twice
        tb = _start(b, "careful")
        assert tb is not None  # the discarded batch is reassigned
        _answer_all(b, tb, fx.truth)
        s = admin.get("/admin/api/summary", headers={"Authorization": f"Bearer {ADMIN}"}).json()
        (batch,) = s["batches"]
        assert (batch["completed"], batch["discarded"]) == (2, 1)
        rates = {x["annotator_id"]: x["pass_rate"] for x in s["annotators"]}
        assert rates == {"careless": 0.0, "careful": 1.0}
    assert len(Workspace(fx.ws).read("judgements")) == 12
    states = Workspace(fx.ws).read("assignments").to_pylist()
    assert sorted(r["state"] for r in states) == ["active", "active", "completed", "completed"]


def test_simultaneous_starts_never_hand_out_one_batch_twice(tmp_path):
    """A study's launch: many annotators open the link at the same moment, one of them in three tabs."""
    fx = build_study(tmp_path, main_batches=6, main_tasks=3, main_gold=1, screening=False)
    app = create_app(fx.ws, fx.tasks_dir)
    pids = [f"burst-{k}" for k in range(5)] + ["burst-0", "burst-0"]

    async def burst() -> list[httpx.Response]:
        transport = httpx.ASGITransport(app=app)
        clients = [httpx.AsyncClient(transport=transport, base_url="http://t") for _ in pids]
        try:
            starts = [c.get("/start", params={"PROLIFIC_PID": p}) for c, p in zip(clients, pids, strict=True)]
            return await asyncio.gather(*starts)
        finally:
            for c in clients:
                await c.aclose()
            await app.state.study.close()

    responses = asyncio.run(burst())
    assert [r.status_code for r in responses] == [302] * len(pids)
    tokens = [r.headers["location"] for r in responses]
    assert tokens[0] == tokens[5] == tokens[6] and len(set(tokens)) == 5  # the three tabs share one assignment
    rows = Workspace(fx.ws).read("assignments").to_pylist()
    assert len(rows) == 5 and len({r["annotator_id"] for r in rows}) == 5
    assert len({r["batch_id"] for r in rows}) == 5  # no batch given to two annotators


def test_the_memoized_live_state_answers_as_the_library_does(tmp_path):
    """LiveState (reviews memoized) against a HumanState read afresh from the tables, after a study in which
    annotators pass and fail screening, keep and lose main batches, and one batch is still open."""
    from annotation_ui.live_state import LiveState
    from datagen.human import read_state

    fx = build_study(tmp_path, main_batches=4, main_tasks=4, main_gold=2)
    clock = Clock()
    app = create_app(fx.ws, fx.tasks_dir, clock=clock)
    live = app.state.study.state
    assert isinstance(live, LiveState)
    with TestClient(app) as c:
        plan = [("m-good", good_answer, good_answer), ("m-careless", good_answer, bad_answer),
                ("m-bad", bad_answer, None), ("m-good2", good_answer, good_answer)]
        for pid, screening, main in plan:
            c.cookies.clear()
            _answer_all(c, _start(c, pid), fx.truth, answer=screening)
            if main is not None:
                _answer_all(c, _start(c, pid), fx.truth, answer=main)
                live.next_batch(pid, clock.now)  # asked (and memoized) between the writes, as /start does
        c.cookies.clear()
        token = _start(c, "m-open")
        first = c.get(f"/api/a/{token}/tasks/0").json()["task_id"]
        assert c.post(f"/api/a/{token}/tasks/0", json=good_answer(fx.truth[first])).status_code == 200
    fresh = read_state(Workspace(fx.ws))
    ids = [p for p, *_ in plan] + ["m-open", "m-new"]
    assert [live.next_batch(a, clock.now) for a in ids] == [fresh.next_batch(a, clock.now) for a in ids]
    assert [live.annotator_status(a) for a in ids] == [fresh.annotator_status(a) for a in ids]
    assert [r.__dict__ for r in live.final_reviews()] == [r.__dict__ for r in fresh.final_reviews()]
    assert live.pass_rates() == fresh.pass_rates()
    verdicts = {str(r.verdict) for r in fresh.final_reviews()}
    assert {"qualified", "not_qualified", "accepted", "discarded"} <= verdicts  # every path was taken
    # a judgement alone (no assignments row after it) that completes an assignment changes its review
    aid = next(a for a, row in live.assignments.items() if row["annotator_id"] == "m-open")
    assert live.review(aid) is None
    batch = next(b for b in fx.batches.values() if b["kind"] == "screening")
    rest = [{"judgement_id": f"j-extra-{k}", "assignment_id": aid, "task_id": tid, "annotator_id": "m-open",
             "submitted_at": clock.now, **good_answer(fx.truth[tid])}
            for k, tid in enumerate(batch["task_ids"]) if tid not in live.judgements[aid]]
    for j in rest:
        live.add_judgement(j)
    fresh = read_state(Workspace(fx.ws), extra_judgements=rest)
    assert live.review(aid) is not None and live.review(aid).__dict__ == fresh.review(aid).__dict__
    assert live.annotator_status("m-open") == fresh.annotator_status("m-open") == "qualified"


def test_admin_pages_need_the_token(tmp_path):
    fx = build_study(tmp_path, main_batches=1, screening=False)
    with TestClient(create_app(fx.ws, fx.tasks_dir, overrides=["annotation.admin_token=" + ADMIN])) as c:
        assert c.get("/admin", follow_redirects=False).headers["location"] == "/admin/login"
        assert c.get("/admin/api/summary").status_code == 401
        assert c.get("/admin/api/summary", headers={"Authorization": "Bearer " + ADMIN[:-1]}).status_code == 401
        assert c.post("/admin/login", content=b"token=wrong", follow_redirects=False).status_code == 403
        r = c.post("/admin/login", content=f"token={ADMIN}".encode(), follow_redirects=False)
        assert r.status_code == 303
        page = c.get("/admin")
        assert page.status_code == 200 and "main-0000" in page.text
        assert "script-src 'self'" in page.headers["content-security-policy"]


def test_pages_escape_what_they_show():
    hostile = "<script>alert(1)</script>"
    html = _page("admin.html", batches=[{"batch_id": hostile, "kind": "main", "tasks": 1, "open": 0, "expired": 0,
                                         "completed": 0, "accepted": 0, "discarded": 0, "answers": 0}],
                 annotators=[{"annotator_id": hostile, "screening": "x", "main_completed": 0, "main_kept": 0,
                              "pass_rate": None, "answers": 0}], generated_at="now").body.decode()
    assert "<script>alert" not in html and html.count("&lt;script&gt;alert(1)&lt;/script&gt;") == 2
    html = _page("message.html", title=hostile, message=hostile).body.decode()
    assert "<script>alert" not in html


def test_admin_pages_are_disabled_without_a_token(tmp_path, caplog):
    fx = build_study(tmp_path, main_batches=1, screening=False)
    with caplog.at_level(logging.WARNING, logger="annotation_ui"):
        app = create_app(fx.ws, fx.tasks_dir)
    assert any("admin pages are disabled" in r.message for r in caplog.records)
    assert any("no screening batch" in r.message for r in caplog.records)
    with TestClient(app) as c:
        for url in ("/admin", "/admin/login", "/admin/api/summary"):
            assert c.get(url, headers={"Authorization": "Bearer "}).status_code == 404
        t = _start(c, "direct")  # no screening batch in DIR: straight to a main batch
        assert c.get(f"/api/a/{t}/tasks/0").json()["task_id"].startswith("main-")


def test_start_needs_a_valid_participant_id_under_the_configured_name(tmp_path):
    fx = build_study(tmp_path, main_batches=1, screening=False)
    app = create_app(fx.ws, fx.tasks_dir, overrides=["annotation.participant_param=WORKER_ID"])
    with TestClient(app) as c:
        assert c.get("/start", params={"PROLIFIC_PID": "x"}).status_code == 400
        r = c.get("/start", params={"WORKER_ID": "<b>x</b>"})
        assert r.status_code == 400 and "<b>x" not in r.text
        assert c.get("/start", params={"WORKER_ID": "w1"}, follow_redirects=False).status_code == 302


def test_the_annotation_section_is_validated(tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    assert "[annotation]" in (ws.root / "datagen.toml").read_text()
    with pytest.raises(ConfigError, match="annotation.admin_token"):
        ws.config(["annotation.admin_token=short"])
    with pytest.raises(ConfigError, match="annotation.participant_param"):
        ws.config(["annotation.participant_param=a b"])


def test_a_tasks_dir_the_app_cannot_serve_is_refused_naming_the_file(tmp_path):
    fx = build_study(tmp_path, main_batches=1, screening=False)
    m = fx.tasks_dir / "batches" / "main-0000.json"
    data = json.loads(m.read_text())
    data["tasks"][0]["image"] = "../../etc/passwd"
    m.write_text(json.dumps(data))
    with pytest.raises(TasksDirError, match=r"main-0000\.json: task 'main-0000:t000': image"):
        load_tasks_dir(fx.tasks_dir)
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "serve-annotation", "-w", str(fx.ws), "--tasks",
                        str(fx.tasks_dir), "--port", "1"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "main-0000.json" in r.stderr
