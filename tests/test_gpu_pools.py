"""GPU stages: under ``--executor ray`` an actor pool (one actor per GPU, the model loaded once per actor,
shards in batches), locally one worker per visible GPU or one worker on the CPU. Ray's logical GPUs
(``ray.init(num_gpus=2)``) stand in for real ones: nothing here needs a GPU."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from datagen.engine.contract import get_stage
from datagen.engine.devices import visible_gpus
from datagen.engine.runner import run_stages, stage_status
from tests.workspace_fixtures import make_toy_workspace

REPO = Path(__file__).resolve().parents[1]
N_IMAGES, SHARD_SIZE = 8, 2  # 4 shards of 6 annotations, batches of 3


def _rows(ws):
    return ws.query("SELECT annotation_id, image_id, shard, value, batch_len FROM toy_model_out "
                    "ORDER BY annotation_id").to_pylist()


def _loads(ws) -> list[tuple[int, str, str]]:
    """(pid, CUDA_VISIBLE_DEVICES, DATAGEN_GPU) of each model load."""
    lines = (ws.root / "model_loads.txt").read_text().splitlines()
    return [(int(p[0]), *(p[1:] + ["", ""])[:2]) for p in (ln.split(" ") for ln in lines)]


def _shard_runs(ws) -> list[int]:
    return sorted(int(x) for x in (ws.root / "shard_runs.txt").read_text().split())


@pytest.fixture
def reference(tmp_path, monkeypatch):
    """The toy GPU model stage where no GPU is visible: one worker (this process), even with --workers 2."""
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert visible_gpus() == []
    ws = make_toy_workspace(tmp_path / "ref", n_images=N_IMAGES, shard_size=SHARD_SIZE)
    rep = run_stages(ws, ["toy_model"], workers=2)
    assert rep.ok and rep.stages[0].shards_run == 4
    return ws


def test_cpu_model_stage_runs_one_worker_loading_once(reference):
    assert _loads(reference) == [(os.getpid(), "", "")]
    assert _shard_runs(reference) == [0, 1, 2, 3]
    rows = _rows(reference)
    assert len(rows) == N_IMAGES * 3 and {r["batch_len"] for r in rows} == {3}
    st = next(r for r in stage_status(reference) if r["stage"] == "toy_model")
    assert st["model_loads"] == "test.toy_model x1"


def test_resources_follow_the_backend_device():
    stage = get_stage("toy_model")
    from datagen.config import Config

    assert stage.resources_for(Config.from_dict({"toy_model": {}})).gpus == 1
    assert stage.resources_for(Config.from_dict({"toy_model": {"device": "cpu"}})).gpus == 0


def test_local_executor_one_worker_per_visible_gpu(tmp_path, reference, monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    assert visible_gpus() == ["0", "1"]
    ws = make_toy_workspace(tmp_path / "gpus", n_images=N_IMAGES, shard_size=SHARD_SIZE)
    rep = run_stages(ws, ["toy_model"], workers=1)
    assert rep.ok and rep.stages[0].shards_run == 4
    loads = _loads(ws)
    # each worker process narrowed to its own GPU (by worker index), its model loaded once
    assert 1 <= len(loads) <= 2 and len({p for p, _, _ in loads}) == len(loads)
    assert all(cvd == given and cvd in ("0", "1") for _, cvd, given in loads)
    assert len({cvd for _, cvd, _ in loads}) == len(loads)
    assert os.getpid() not in {p for p, _, _ in loads}
    assert sum(rep.stages[0].loads.values()) == len(loads)
    assert _shard_runs(ws) == [0, 1, 2, 3]
    assert _rows(ws) == _rows(reference)


@pytest.mark.ray
def test_ray_actor_pool_on_two_logical_gpus(tmp_path, reference, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")  # Ray refuses logical GPUs that the variable hides
    ws = make_toy_workspace(tmp_path / "ray", n_images=N_IMAGES, shard_size=SHARD_SIZE)
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    try:
        rep = run_stages(ws, ["toy_model"], executor="ray")
    finally:
        ray.shutdown()
    assert rep.ok and rep.stages[0].shards_run == 4, rep.stages[0].failures
    loads = _loads(ws)
    # two actors, one per GPU (Ray narrows CUDA_VISIBLE_DEVICES), each loaded the model exactly once
    assert len(loads) == 2 and len({p for p, _, _ in loads}) == 2
    assert sorted(cvd for _, cvd, _ in loads) == ["0", "1"]
    assert rep.stages[0].loads == {"test.toy_model": 2}
    recorded = ws.read("backend_loads").to_pylist()
    assert sorted(r["device"] for r in recorded) == ["cuda:0", "cuda:1"]
    assert {r["backend"] for r in recorded} == {"test.toy_model"}
    st = next(r for r in stage_status(ws) if r["stage"] == "toy_model")
    assert st["model_loads"] == "test.toy_model x2" and st["done"] == 4
    # every shard done exactly once, the same rows (and batches) as the local executor
    assert _shard_runs(ws) == [0, 1, 2, 3]
    assert _rows(ws) == _rows(reference)
