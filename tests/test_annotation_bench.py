"""The loopback load test of the annotation app (benchmarks/bench_annotation.py) at a small scale: it stops by
itself after its fixed number of requests and accounts for every acknowledged answer."""

from __future__ import annotations

import pytest

pytest.importorskip("uvicorn", reason="the annotation extra (fastapi, uvicorn) is not installed")

from benchmarks.bench_annotation import report, run_load  # noqa: E402
from tests.annotation_fixtures import build_study  # noqa: E402


def test_the_load_test_runs_its_fixed_requests_and_loses_nothing(tmp_path):
    fx = build_study(tmp_path, main_batches=0, screening=True)
    r = run_load(fx, annotators=8, concurrency=4, tasks_each=5)
    assert r["errors"] == [] and r["lost"] == []
    assert r["acknowledged"] == 8 * 5
    assert {k: r[k]["n"] for k in ("start", "page", "task_fetch", "submit")} == {
        "start": 8, "page": 8, "task_fetch": 40, "submit": 40}
    assert r["requests"] == 8 * (2 + 2 * 5)
    text = report(r)
    assert "task_fetch" in text and "p95" in text and "lost 0" in text
