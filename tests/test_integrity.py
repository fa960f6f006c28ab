"""Damaged parts are found and repaired: checksums recorded at commit, ``status`` shows ``corrupt``
(cheap check), a plain ``run`` redoes the shards and marks downstream stale, ``datagen verify
[--repair]`` checks everything, and no command prints a traceback for a bad file (issue 12, item 2)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from datagen import partsums
from datagen.engine.damage import DamagedWorkspaceError, scan
from datagen.engine.runner import run_stages, stage_status
from datagen.integrity import repair, verify
from datagen.store import Workspace
from tests.ingest_fixtures import coco_dict, lvis_dict, write_images, write_json
from tests.workspace_fixtures import make_toy_workspace

REPO = Path(__file__).resolve().parents[1]
PLAN = ["toy", "toy_sum"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "datagen.cli", *args], capture_output=True, text=True, cwd=REPO)


def _toy_rows(ws: Workspace) -> list[dict]:
    return ws.query("SELECT annotation_id, value, draws FROM toy_out ORDER BY annotation_id").to_pylist()


def _sum_rows(ws: Workspace) -> list[dict]:
    # Rounded: a float sum's last bits depend on the order DuckDB adds the rows in.
    return ws.query("SELECT category_id, n, round(total, 9) AS total FROM toy_sum ORDER BY 1").to_pylist()


def _state(ws: Workspace, stage: str) -> dict:
    return next(r for r in stage_status(ws) if r["stage"] == stage)


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _flip_middle_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture
def toy(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=8, anns_per_image=3, shard_size=2)
    assert run_stages(ws, PLAN, workers=1).ok
    return ws


def test_every_committed_part_has_its_size_and_checksum(toy):
    part = toy.table_dir("toy_out") / "toy-000001.parquet"
    side = partsums.read_sidecar(part)
    assert side is not None and side["size"] == part.stat().st_size
    assert side["sha256"] == partsums.digest(part)[1]
    for table in ("images", "annotations", "stage_runs", "toy_sum"):
        assert all(partsums.read_sidecar(p) for p in toy.parts(table)), table
    # Removing a part removes its record too (nothing claims a part that is gone on purpose).
    toy.write_part("errors", "toy-000009.parquet", toy.read("errors").slice(0, 0))
    assert toy.remove_parts("errors", "toy-000009.parquet") == 1
    assert not partsums.sidecar_path(toy.table_dir("errors") / "toy-000009.parquet").exists()
    assert scan(toy) == []


def test_truncated_stage_part_is_corrupt_in_status_and_a_plain_run_redoes_it(toy):
    before, sums_before = _toy_rows(toy), _sum_rows(toy)
    part = toy.table_dir("toy_out") / "toy-000001.parquet"
    _truncate(part)
    # Before: a traceback (or "done" everywhere); now the shard is corrupt and what follows is stale.
    p = _cli("status", "-w", str(toy.root), "--json")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    rows = {r["stage"]: r for r in json.loads(p.stdout)}
    assert rows["toy"]["corrupt"] == 1 and rows["toy"]["done"] == 3
    assert rows["toy_sum"]["stale"] == 1 and rows["toy_sum"]["done"] == 0
    assert "tables/toy_out/toy-000001.parquet: truncated" in p.stderr and "--stage toy" in p.stderr
    plan = json.loads(_cli("run", "-w", str(toy.root), "--stage", "toy_sum", "--plan", "--json").stdout)
    assert plan == [{"stage": "toy", "shards_to_run": 1, "reason": "1 corrupt"},
                    {"stage": "toy_sum", "shards_to_run": 1, "reason": "1 stale"}]
    # Before: the run skipped everything and exited 0. Now it redoes the shard, then what read it.
    p = _cli("run", "-w", str(toy.root), "--stage", "toy_sum", "--workers", "1")
    assert p.returncode == 0, p.stderr
    assert _toy_rows(toy) == before and _sum_rows(toy) == sums_before
    assert _state(toy, "toy")["done"] == 4 and _state(toy, "toy_sum")["done"] == 1
    assert scan(toy) == []


def test_redoing_a_corrupt_shard_leaves_downstream_stale_on_disk(toy):
    _truncate(toy.table_dir("toy_out") / "toy-000002.parquet")
    rep = run_stages(toy, ["toy"], workers=1)  # only the damaged stage
    assert rep.ok and rep.stages[0].shards_run == 1
    # The damage is gone, yet toy_sum read the damaged shard's rows: it stays stale until it reruns.
    assert _state(toy, "toy")["done"] == 4 and _state(toy, "toy_sum")["stale"] == 1
    assert run_stages(toy, PLAN, workers=1).stages[1].shards_run == 1


def test_truncated_stage_runs_part_never_crashes_and_the_shard_is_redone(toy):
    _truncate(toy.table_dir("stage_runs") / "toy-000000.parquet", 0.3)
    p = _cli("status", "-w", str(toy.root))
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "tables/stage_runs/toy-000000.parquet" in p.stderr
    assert _state(toy, "toy")["corrupt"] == 1
    rep = run_stages(toy, PLAN, workers=1)
    assert rep.ok and [s.shards_run for s in rep.stages] == [1, 1]
    assert scan(toy) == []


def test_damaged_ingest_part_stops_run_with_the_file_and_the_fix(toy):
    part = toy.table_dir("annotations") / "ingest-b0-0.parquet"
    _truncate(part)
    p = _cli("status", "-w", str(toy.root))
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "tables/annotations/ingest-b0-0.parquet: truncated" in p.stderr and "verify" in p.stderr
    for args in (("run", "--stage", "toy"), ("run", "--stage", "toy", "--plan"), ("stats",), ("eval", "candidates")):
        p = _cli(*args, "-w", str(toy.root))
        assert p.returncode == 1, (args, p.stderr)
        assert "Traceback" not in p.stderr and "ingest-b0-0.parquet" in p.stderr, (args, p.stderr)
        assert f"datagen verify -w {toy.root} --repair" in p.stderr, (args, p.stderr)
    p = _cli("sql", "-w", str(toy.root), "SELECT count(*) FROM annotations")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "datagen verify" in p.stderr, p.stderr
    with pytest.raises(DamagedWorkspaceError, match="ingest-b0-0.parquet"):
        run_stages(toy, ["toy"], workers=1)
    p = _cli("verify", "-w", str(toy.root), "--json")
    assert p.returncode == 1
    damage = json.loads(p.stdout)["damage"]
    assert [(d["file"], d["owner"], d["batch"]) for d in damage] == [
        ("tables/annotations/ingest-b0-0.parquet", "ingest", "b0")]


def _scramble_pages(path: Path) -> None:
    """Overwrite a part's data pages, keeping its size, magic and footer: only its checksum tells."""
    data = bytearray(path.read_bytes())
    footer = int.from_bytes(data[-8:-4], "little")
    body_end = len(data) - 8 - footer
    data[4:body_end] = bytes((i * 37 + 11) % 256 for i in range(body_end - 4))
    path.write_bytes(bytes(data))


def test_same_size_damage_to_an_ingest_part_is_named_not_a_traceback(toy):
    _scramble_pages(toy.table_dir("annotations") / "ingest-b0-0.parquet")
    p = _cli("status", "-w", str(toy.root))  # the cheap check passes; the read fails; the checksum tells
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "tables/annotations/ingest-b0-0.parquet: checksum mismatch" in p.stderr
    for args in (("run", "--stage", "toy"), ("stats",)):
        p = _cli(*args, "-w", str(toy.root))
        assert p.returncode == 1 and "Traceback" not in p.stderr, (args, p.stderr)
        assert "ingest-b0-0.parquet" in p.stderr and "datagen verify" in p.stderr, (args, p.stderr)
    p = _cli("sql", "-w", str(toy.root), "SELECT sum(area) FROM annotations")
    assert p.returncode == 2 and "ingest-b0-0.parquet" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_checksum_mismatch_is_found_by_verify_and_repaired(toy):
    before = _toy_rows(toy)
    part = toy.table_dir("toy_out") / "toy-000003.parquet"
    _flip_middle_byte(part)  # same size, footer intact: only the checksum tells
    assert _state(toy, "toy")["corrupt"] == 0
    p = _cli("verify", "-w", str(toy.root))
    assert p.returncode == 1 and "tables/toy_out/toy-000003.parquet: checksum mismatch" in p.stdout, p.stdout
    assert "--repair" in p.stderr
    p = _cli("verify", "-w", str(toy.root), "--repair", "--workers", "1")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "redone: toy (1 shards)" in p.stdout
    assert _toy_rows(toy) == before
    assert list((toy.root / "quarantine").rglob("toy-000003.parquet"))  # set aside, never deleted
    assert _state(toy, "toy_sum")["stale"] == 1  # downstream of the redone shard
    assert run_stages(toy, PLAN, workers=1).ok
    assert _cli("verify", "-w", str(toy.root)).returncode == 0


def test_parts_without_checksums_are_decoded_and_recorded_by_repair(toy):
    part = toy.table_dir("toy_out") / "toy-000000.parquet"
    partsums.sidecar_path(part).unlink()  # a part written before checksums existed
    rep = verify(toy)
    assert rep.clean and rep.unrecorded == 1
    rep = repair(toy)
    assert rep.ok and any("recorded the checksums of 1 parts" in a for a in rep.actions)
    assert partsums.read_sidecar(part)["sha256"] == partsums.digest(part)[1]
    # Such a part that does not decode is damage.
    partsums.sidecar_path(part).unlink()
    _scramble_pages(part)
    rep = verify(toy)
    assert [d.path for d in rep.damage] == [part] and "unreadable" in rep.damage[0].problem


def test_builtin_priors_part_is_loaded_again(tmp_path):
    from datagen.priors.table import load_builtin_priors, read_priors

    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    n = load_builtin_priors(ws)
    _truncate(ws.table_dir("size_priors") / "priors-builtin.parquet")
    with pytest.raises(DamagedWorkspaceError, match="priors-builtin.parquet"):
        run_stages(ws, ["toy"], workers=1)
    rep = repair(ws)
    assert rep.ok and read_priors(ws, "builtin").num_rows == n
    # User priors cannot be recomputed: set aside, and the fix is named.
    ws.write_part("size_priors", "user.parquet", read_priors(ws, "builtin").slice(0, 2))
    _truncate(ws.table_dir("size_priors") / "user.parquet")
    rep = repair(ws)
    assert not rep.ok and any("datagen priors import" in u for u in rep.unresolved)
    assert scan(ws) == []


@pytest.fixture
def two_sources(tmp_path):
    images = write_images(tmp_path / "images")
    coco, lvis = write_json(tmp_path / "coco.json", coco_dict()), write_json(tmp_path / "lvis.json", lvis_dict())
    ws = Workspace.init(tmp_path / "ws")
    for f, src in ((coco, "coco"), (lvis, "lvis")):
        p = _cli("ingest", "coco", str(f), "--images", str(images), "--source", src, "-w", str(ws.root))
        assert p.returncode == 0, p.stderr
    return ws, images, coco, lvis


def _annotations(ws):
    return ws.query("SELECT * EXCLUDE (ingest_batch) FROM annotations ORDER BY annotation_id").to_pylist()


def test_repair_sets_a_damaged_ingest_batch_aside_and_names_the_file_to_ingest_again(two_sources):
    ws, images, coco, lvis = two_sources
    before = _annotations(ws)
    lvis_part = next(p for p in ws.parts("annotations")
                     if partsums.read_sidecar(p)["source"] == "lvis")
    _truncate(lvis_part)
    p = _cli("verify", "-w", str(ws.root), "--repair")
    assert p.returncode == 1, p.stdout + p.stderr  # something is left for the user: the re-ingest
    assert "Traceback" not in p.stderr and f"{lvis}" in p.stderr
    assert f"datagen ingest coco -w {ws.root} {lvis} --images DIR --source lvis --split train" in p.stderr
    # The whole LVIS batch is set aside (no half batch), COCO's rows stay; the workspace is consistent.
    assert {r["source"] for r in ws.query("SELECT DISTINCT source FROM annotations").to_pylist()} == {"coco"}
    assert not ws.query("SELECT * FROM image_sources WHERE source = 'lvis'").num_rows
    assert _cli("verify", "-w", str(ws.root)).returncode == 0
    p = _cli("ingest", "coco", str(lvis), "--images", str(images), "--source", "lvis", "-w", str(ws.root))
    assert p.returncode == 0, p.stderr
    assert _annotations(ws) == before  # EXCEPT ALL diff 0: the same rows as before the damage


def test_a_damaged_batch_takes_the_batches_built_on_its_images_with_it(two_sources):
    ws, images, coco, lvis = two_sources
    coco_images = next(p for p in ws.parts("images") if partsums.read_sidecar(p)["source"] == "coco")
    _truncate(coco_images)
    rep = repair(ws)
    assert not rep.ok
    todo = "\n".join(rep.unresolved)
    assert str(coco) in todo and str(lvis) in todo and "built on the images of a damaged batch" in todo
    assert todo.index(str(coco)) < todo.index(str(lvis))  # ingest them again in their order
    assert ws.query("SELECT count(*) AS n FROM annotations").to_pylist() == [{"n": 0}]
    assert scan(ws) == []


@pytest.mark.slow
def test_damaged_artifact_is_found_and_its_shard_redone(tmp_path):
    from datagen.ingest import ingest_coco, ingest_omni3d
    from datagen.synth import generate_scenes

    scenes = tmp_path / "scenes"
    generate_scenes(scenes, 2, 3, width=160, height=120)
    ws = Workspace.init(tmp_path / "ws")
    ingest_coco(ws, scenes / "coco.json", scenes, source="synth")
    ingest_omni3d(ws, scenes / "omni3d.json", scenes, depth_dir=scenes / "depth")
    assert run_stages(ws, ["geometry"], workers=1).ok
    depth = sorted((ws.root / "artifacts" / "depth").rglob("*.npy"))
    assert depth
    _flip_middle_byte(depth[0])
    rep = verify(ws)
    assert [a.path for a in rep.artifact_damage] == [depth[0]] and "does not match its name" in \
        rep.artifact_damage[0].problem
    rep = repair(ws, workers=1)
    assert rep.ok, rep.unresolved
    assert rep.run is not None and rep.run.stages[-1].shards_run >= 1
    assert verify(ws).clean
