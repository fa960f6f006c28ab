"""The LLM client's circuit breaker: an endpoint that hangs or refuses stops the batch after
``breaker_failures`` consecutive transport failures, and the rest is recorded as not sent (issue 12,
item 9)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import BaseModel

from datagen.engine.runner import run_stages
from datagen.models.llm_client import ChatRequest, LLMClient
from datagen.models.llm_config import LLMEndpointConfig
from datagen.priors import estimate_priors
from tests.fake_openai_server import FakeOpenAIServer, reply_json, slow, status
from tests.test_priors import GOOD, llm_sets, make_ws

REPO = Path(__file__).resolve().parents[1]


class Size(BaseModel):
    width: float


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy",
                "OPENAI_API_KEY", "DATAGEN_LLM_BASE_URL", "DATAGEN_LLM_MODEL", "DATAGEN_LLM_API_KEY_ENV"):
        monkeypatch.delenv(var, raising=False)


def _config(base_url: str, **kw: object) -> LLMEndpointConfig:
    values: dict[str, object] = {"base_url": base_url, "model": "fake", "timeout_s": 0.2, "max_retries": 3,
                                 "backoff_base_s": 0.001, "backoff_max_s": 0.005, "max_concurrency": 2,
                                 "requests_per_minute": 0.0, "max_reasks": 0, "breaker_failures": 3}
    values.update(kw)
    return LLMEndpointConfig(**values)


def _requests(n: int) -> list[ChatRequest]:
    return [ChatRequest(f"r{i}", [{"role": "user", "content": f"size of object {i}?"}], Size) for i in range(n)]


def _refused_url() -> str:
    with FakeOpenAIServer() as srv:
        url = srv.base_url
    return url  # nothing listens there once the server stopped


def test_hanging_endpoint_trips_the_breaker_and_the_rest_is_not_sent():
    with FakeOpenAIServer(default=slow(30.0)) as srv:
        with LLMClient(_config(srv.base_url), None) as client:
            results = client.chat_many(_requests(20))
        sent = srv.request_count
    kinds = [r.error_kind for r in results]
    assert not any(r.ok for r in results)
    # Before: 20 requests x 4 attempts, each waiting out its timeout. Now at most the threshold plus
    # what was already on the wire when it tripped (max_concurrency - 1) reach the server.
    assert sent <= 3 + 2 - 1
    assert kinds.count("not_sent") >= 20 - sent and set(kinds) <= {"timeout", "not_sent"}
    assert client.stats.not_sent == kinds.count("not_sent")
    assert client.stats.breaker and "3 consecutive connection failures or timeouts" in client.stats.breaker
    not_sent = next(r for r in results if r.error_kind == "not_sent")
    assert not_sent.attempts == 0 and "circuit breaker opened" in (not_sent.error or "")


def test_refused_connections_trip_the_breaker():
    url = _refused_url()
    with LLMClient(_config(url, breaker_failures=4, max_retries=5), None) as client:
        results = client.chat_many(_requests(30))
    assert client.stats.sent <= 4 + 2 - 1
    assert [r.error_kind for r in results].count("not_sent") >= 30 - client.stats.sent
    assert "connection" in (client.stats.breaker or "")


def test_a_reply_resets_the_count_and_zero_disables_the_breaker():
    # Alternating timeouts and good replies never reach 2 consecutive failures: nothing is stopped.
    script = [slow(30.0), reply_json({"width": 1.0})] * 4
    with FakeOpenAIServer(script, default=reply_json({"width": 1.0})) as srv:
        with LLMClient(_config(srv.base_url, breaker_failures=2, max_concurrency=1), None) as client:
            results = client.chat_many(_requests(4))
    assert all(r.ok for r in results) and client.stats.breaker is None
    # 5xx replies are answers: the endpoint is up, so they never open the breaker.
    with FakeOpenAIServer(default=status(503)) as srv:
        with LLMClient(_config(srv.base_url, breaker_failures=1, max_retries=1), None) as client:
            results = client.chat_many(_requests(3))
    assert [r.error_kind for r in results] == ["http_status"] * 3 and client.stats.breaker is None
    url = _refused_url()
    with LLMClient(_config(url, breaker_failures=0, max_retries=0), None) as client:
        results = client.chat_many(_requests(5))
    assert [r.error_kind for r in results] == ["connection"] * 5 and client.stats.sent == 5


def test_priors_estimate_records_not_sent_rows_and_exits_1(tmp_path):
    cats = [f"thing{i}" for i in range(12)]
    ws = make_ws(tmp_path / "ws", cats)
    url = _refused_url()
    sets = [*llm_sets(url), "llm.max_concurrency=2", "llm.breaker_failures=3", "llm.max_retries=5"]
    rep = estimate_priors(ws, ws.config(sets), progress=False)
    assert rep.breaker and rep.not_sent >= 12 - (3 + 1)
    errors = ws.query("SELECT kind, count(*) AS n FROM errors WHERE stage = 'priors' GROUP BY 1").to_pylist()
    by_kind = {e["kind"]: e["n"] for e in errors}
    assert by_kind.get("not_sent") == rep.not_sent and sum(by_kind.values()) == 12
    assert any(f"{rep.not_sent} requests not sent" in line for line in rep.lines)

    cmd = [sys.executable, "-m", "datagen.cli", "priors", "estimate", "-w", str(ws.root)]
    for s in sets:
        cmd += ["--set", s]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "circuit breaker opened" in p.stdout + p.stderr and "not sent" in p.stdout + p.stderr


def test_priors_stage_fails_when_the_breaker_opens_and_a_rerun_asks_again(tmp_path):
    ws = make_ws(tmp_path / "ws", ["chair", "cup", "lamp", "sofa"])
    url = _refused_url()
    sets = [*llm_sets(url), "priors.backend=llm", "llm.max_concurrency=1", "llm.breaker_failures=2"]
    rep = run_stages(ws, ["priors"], sets)
    assert not rep.ok and "circuit breaker opened" in rep.stages[0].failures[0]
    assert "not sent" in rep.stages[0].failures[0]
    # The endpoint is back: the failed stage reruns and asks for every category.
    with FakeOpenAIServer(default=reply_json(GOOD)) as srv:
        sets = [*llm_sets(srv.base_url), "priors.backend=llm", "llm.max_concurrency=1", "llm.breaker_failures=2"]
        again = run_stages(ws, ["priors"], sets)
        assert again.ok and srv.request_count == 4


def test_breaker_key_is_in_the_config_with_its_default(tmp_path):
    ws = make_ws(tmp_path / "ws", ["chair"])
    assert ws.config()["llm"].breaker_failures == 10 and ws.config()["vlm"].breaker_failures == 10
    assert "breaker_failures = 10" in (ws.root / "datagen.toml").read_text()
    assert json.loads(json.dumps(ws.config(["llm.breaker_failures=0"]).to_dict()))["llm"]["breaker_failures"] == 0
