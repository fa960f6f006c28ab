"""A new user's first hour with the CLI: exit codes, export after a partial run, any source name,
--set and --executor everywhere, progress bars, output that survives a pipe.

Most commands run in-process through Typer's CliRunner (stdout and stderr apart, exit codes as the
shell sees them); the pipe and the console script's wrapper run as real subprocesses. The scenes are
two small synthetic frames (320x240), so the stages up to `rules` run in seconds.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from datagen.cli import app
from datagen.engine.planner import until_closure
from datagen.engine.runner import run_stages
from datagen.outcome import EXIT_BUSY, EXIT_FAILED, EXIT_OK, EXIT_USAGE, ingest_outcome, run_outcome
from datagen.prerequisites import pending_stages
from datagen.store import Workspace
from tests.workspace_fixtures import make_toy_workspace

REPO = Path(__file__).resolve().parents[1]
SAMPLE_SETS = ["sample.val_images=1", "sample.test_images=1", "sample.min_per_category=1"]


def cli(*args) -> tuple[int, str, str]:
    r = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.stdout, r.stderr


def sets(items: list[str]) -> list[str]:
    return [x for item in items for x in ("--set", item)]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from datagen.synth import generate_scenes

    root = tmp_path_factory.mktemp("tiny") / "scenes"
    generate_scenes(root, 2, 3, width=320, height=240)
    return root


@pytest.fixture(scope="module")
def ruled(tiny, tmp_path_factory) -> Workspace:
    """Synth frames with depth, every stage up to `rules` run (so `select` has not)."""
    from datagen.ingest import ingest_coco, ingest_omni3d

    ws = Workspace.init(tmp_path_factory.mktemp("ruled") / "ws")
    ingest_coco(ws, tiny / "coco.json", tiny, source="synth")
    ingest_omni3d(ws, tiny / "omni3d.json", tiny, depth_dir=tiny / "depth")
    rep = run_stages(ws, until_closure("rules"), workers=1)
    assert rep.ok and rep.stages[-1].stage == "rules"
    return ws


def copy_ws(ws: Workspace, dst: Path) -> Workspace:
    shutil.copytree(ws.root, dst)  # keeps mtimes: the copy's finished stages stay done
    return Workspace.open(dst)


def coco_only(tiny: Path, root: Path, source: str = "coco") -> Workspace:
    """The synth frames' COCO file alone: photos without depth, as COCO itself is."""
    from datagen.ingest import ingest_coco

    ws = Workspace.init(root)
    ingest_coco(ws, tiny / "coco.json", tiny, source=source)
    return ws


# -- 6. export runs the stages it reads -----------------------------------------------------------
def test_export_after_run_until_rules_runs_select_first_and_reruns_it_when_stale(ruled, tmp_path):
    ws = copy_ws(ruled, tmp_path / "ws")
    # depicted and composite write filter_results too (annotation-level rows), which select reads.
    assert [p.stage for p in pending_stages(ws, ["select"])] == ["composite", "depicted", "priors", "sizes", "cap",
                                                                  "select"]
    code, out, err = cli("export", "-w", ws.root, "--split", "all", "--out", tmp_path / "e1", "--json",
                         "--workers", "1")
    assert code == EXIT_OK, err
    assert "export reads stages that are not up to date" in err and "select (missing)" in err
    rep = json.loads(out)  # stdout is the JSON alone: the upstream run's summary went to stderr
    data = json.loads((tmp_path / "e1" / "all.json").read_text())
    valid = [a for a in data["annotations"] if a["valid3D"]]
    assert rep["valid3D"] == len(valid) > 0
    n_selected = ws.query("SELECT count(candidate_id) AS n FROM selected").to_pylist()[0]["n"]
    assert len(valid) <= n_selected and not pending_stages(ws, ["select"])

    code, _, err = cli("export", "-w", ws.root, "--split", "all", "--out", tmp_path / "e2", "--workers", "1")
    assert code == EXIT_OK and "not up to date" not in err  # all done: nothing to run, nothing said
    toml = ws.root / "datagen.toml"
    toml.write_text(toml.read_text().replace('generator_priority = ["ransac_pca",',
                                             'generator_priority = ["prior_fit", "ransac_pca",'))
    # The cap ranks by the same priority, so it is stale too.
    assert [p.stage for p in pending_stages(ws, ["select"])] == ["cap", "select"]
    code, _, err = cli("export", "-w", ws.root, "--split", "all", "--out", tmp_path / "e3", "--workers", "1")
    assert code == EXIT_OK, err
    assert "select (stale)" in err and not pending_stages(ws, ["select"])


def test_export_of_a_sampled_split_runs_sample_and_a_cli_sample_counts_as_done(ruled, tmp_path):
    ws = copy_ws(ruled, tmp_path / "ws")
    toml = ws.root / "datagen.toml"  # the synth source stands in for COCO/LVIS/Objects365 in the pool
    toml.write_text(re.sub(r"source_shares = \{[^}]*\}", "source_shares = {synth = 1.0}", toml.read_text()))
    code, _, err = cli("export", "-w", ws.root, "--split", "val", "--out", tmp_path / "e1", "--workers", "1",
                       *sets(SAMPLE_SETS))
    assert code == EXIT_OK, err
    assert "sample (missing)" in err and (tmp_path / "e1" / "val.json").exists()
    # `datagen sample` records its run: an export with the same settings then runs nothing.
    code, out, err = cli("sample", "-w", ws.root, *sets(SAMPLE_SETS))
    assert code == EXIT_OK, err
    assert "[val]" in out and "sample val" in err  # the report, and its progress bar
    code, _, err = cli("export", "-w", ws.root, "--split", "test", "--out", tmp_path / "e2", *sets(SAMPLE_SETS))
    assert code == EXIT_OK and "not up to date" not in err, err


def test_export_never_writes_from_stages_that_produced_only_errors(tiny, tmp_path):
    ws = coco_only(tiny, tmp_path / "ws")
    code, out, err = cli("export", "-w", ws.root, "--split", "all", "--out", tmp_path / "exp", "--workers", "1")
    assert code == EXIT_FAILED
    assert "geometry wrote 0 rows" in err and "no_depth" in err and "export not done" in err
    assert not (tmp_path / "exp" / "all.json").exists()


# -- 7. exit codes ---------------------------------------------------------------------------------
def test_a_run_that_produced_nothing_but_errors_exits_1_with_the_fix(tiny, tmp_path):
    ws = coco_only(tiny, tmp_path / "ws")
    code, out, err = cli("run", "-w", ws.root, "--stage", "candidates", "--workers", "1")
    assert code == EXIT_FAILED
    assert "geometry wrote 0 rows and recorded 2 errors" in err
    assert "no_depth: 2" in err and "geometry.depth_backend" in err and "datagen ingest omni3d" in err
    assert "run summary" in out


def test_row_errors_and_nothing_to_do_exit_0(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=4, shard_size=2, bad_every=5)
    code, out, err = cli("run", "-w", ws.root, "--stage", "toy", "--workers", "1")
    assert code == EXIT_OK, err
    assert ws.query("SELECT count(*) AS n FROM errors WHERE stage = 'toy'").to_pylist()[0]["n"] == 3
    code, out, err = cli("run", "-w", ws.root, "--stage", "toy", "--workers", "1")  # everything done
    assert code == EXIT_OK, err


def test_ingest_with_the_wrong_images_folder_exits_1_and_a_reingest_exits_0(tiny, tmp_path):
    ws = Workspace.init(tmp_path / "ws")
    code, out, err = cli("ingest", "coco", "-w", ws.root, tiny / "coco.json", "--images", tmp_path, "--json")
    assert code == EXIT_FAILED
    assert json.loads(out)["images_added"] == 0
    assert "ingested none of its 2 images" in err and "missing_image_file: 2" in err and "--images must be" in err
    # the cause is listed before its consequence (the annotations of skipped images)
    assert err.index("missing_image_file:") < err.index("image_skipped:")
    code, _, err = cli("ingest", "coco", "-w", ws.root, tiny / "coco.json", "--images", tiny)
    assert code == EXIT_OK, err
    code, _, err = cli("ingest", "coco", "-w", ws.root, tiny / "coco.json", "--images", tiny)  # nothing new
    assert code == EXIT_OK, err


def test_outcome_codes_of_reports():
    from datagen.engine.runner import RunReport, StageReport
    from datagen.ingest.report import IngestReport
    from datagen.outcome import ErrorKind
    from schemas import ErrorRow

    empty = StageReport("geometry", "shard", shards_run=2, rows=0, errors=5)
    kinds = [ErrorKind("geometry", "no_depth", 5, "img.png: no depth map")]
    out = run_outcome(RunReport([empty]), kinds)
    assert out.code == EXIT_FAILED and any("no_depth: 5" in line for line in out.lines)
    assert any("geometry.depth_backend" in line for line in out.lines)
    some_rows = StageReport("geometry", "shard", shards_run=2, rows=3, errors=5)
    assert run_outcome(RunReport([some_rows]), kinds).code == EXIT_OK
    nothing_to_do = StageReport("geometry", "shard", shards_skipped=2, rows=0, errors=0)
    assert run_outcome(RunReport([nothing_to_do]), []).code == EXIT_OK
    crashed = StageReport("toy", "shard", shards_run=2, shards_failed=1, rows=4, failures=["toy shard 1: boom"])
    out = run_outcome(RunReport([crashed]), [])
    assert out.code == EXIT_FAILED and "failed toy shard 1: boom" in out.lines
    unknown = run_outcome(RunReport([empty]), [ErrorKind("geometry", "odd_kind", 5, "x")])
    assert any("kind = 'odd_kind'" in line for line in unknown.lines)  # no hint: how to see every message

    err = [ErrorRow(stage="ingest", key=f"coco:{i}", kind="missing_image_file", message="not found") for i in range(3)]
    refused = IngestReport(batch="b", source="coco", file="a.json", images_in_file=3, rows_skipped=3, errors=err)
    out = ingest_outcome(refused)
    assert out.code == EXIT_FAILED and any("missing_image_file: 3" in line for line in out.lines)
    reingest = IngestReport(batch=None, source="coco", file="a.json", images_in_file=3, images_resolved=3,
                            annotations_in_file=4, annotations_resolved=4, rows_skipped=1, errors=err[:1])
    assert ingest_outcome(reingest).code == EXIT_OK
    assert (EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_BUSY) == (0, 1, 2, 3)


def test_usage_errors_exit_2(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    assert cli("run", "-w", ws.root, "--stage", "nope")[0] == EXIT_USAGE
    assert cli("run", "-w", ws.root, "--stage", "toy", "--set", "toy.nope=1")[0] == EXIT_USAGE
    assert cli("export", "-w", ws.root, "--split", "everything", "--out", tmp_path / "x")[0] == EXIT_USAGE
    # the console script's wrapper: a folder that is not a workspace
    p = subprocess.run([sys.executable, "-m", "datagen.cli", "status", "-w", str(tmp_path)], capture_output=True,
                       text=True, cwd=REPO)
    assert p.returncode == EXIT_USAGE and "not a datagen workspace" in p.stderr


# -- 4. the first hour's rough edges ---------------------------------------------------------------
def test_executor_is_a_fixed_choice_even_when_nothing_needs_running(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    assert cli("run", "-w", ws.root, "--stage", "toy", "--workers", "1")[0] == EXIT_OK
    code, _, err = cli("run", "-w", ws.root, "--stage", "toy", "--executor", "rayy")  # toy is done
    assert code == EXIT_USAGE and "rayy" in err
    code, _, err = cli("run", "-w", ws.root, "--stage", "toy", "--set", "workspace.executor=rayy")
    assert code == EXIT_USAGE and "executor" in err
    with pytest.raises(ValueError, match="unknown executor 'rayy'"):
        run_stages(ws, ["toy"], executor="rayy")


def test_status_and_export_take_set(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=8, shard_size=2)
    assert cli("run", "-w", ws.root, "--stage", "toy", "--workers", "1")[0] == EXIT_OK
    code, out, err = cli("status", "-w", ws.root, "--set", "toy.scale=3.0", "--json")
    assert code == EXIT_OK, err
    toy = next(r for r in json.loads(out) if r["stage"] == "toy")
    assert toy["stale"] == 4 and toy["done"] == 0  # judged against the config with the override
    code, out, _ = cli("status", "-w", ws.root, "--json")
    assert next(r for r in json.loads(out) if r["stage"] == "toy")["done"] == 4
    assert cli("status", "-w", ws.root, "--set", "toy.nope=1")[0] == EXIT_USAGE
    for cmd in (["export", "--split", "all", "--out", tmp_path / "x"], ["priors", "export", tmp_path / "p.json"],
                ["priors", "import", "--builtin"], ["sample"]):
        code, _, err = cli(*cmd, "-w", ws.root, "--set", "nosection.key=1")
        assert code == EXIT_USAGE and "unknown section" in err, (cmd, err)


def test_any_source_name_keeps_stable_dataset_ids(tiny, tmp_path):
    from datagen.ingest.sources import dataset_ids

    ws = Workspace.init(tmp_path / "ws")
    code, _, err = cli("ingest", "coco", "-w", ws.root, tiny / "coco.json", "--images", tiny, "--source", "my_photos")
    assert code == EXIT_OK, err
    assert "coco.json: annotations" in err and "commit" in err  # the ingest's progress bars
    ids = ws.query("SELECT DISTINCT split_part(annotation_id, ':', 1) AS p FROM annotations").to_pylist()
    assert ids == [{"p": "my_photos"}]
    code, _, err = cli("ingest", "omni3d", "-w", ws.root, tiny / "omni3d.json", "--images", tiny, "--depth",
                       tiny / "depth", "--source", "scans-v2.1")
    assert code == EXIT_OK, err
    assert cli("ingest", "coco", "-w", ws.root, tiny / "coco.json", "--images", tiny, "--source", "lvis")[0] == 0
    table = {r["source"]: r["dataset_id"] for r in ws.query("SELECT * FROM sources").to_pylist()}
    # known sources keep their enum position (lvis 1) whenever they come; new names take the next free ids
    assert table == {"my_photos": 6, "scans-v2.1": 7, "lvis": 1}
    assert dataset_ids(ws)["coco"] == 0 and dataset_ids(ws)["synth"] == 5

    code, _, err = cli("export", "-w", ws.root, "--split", "all", "--format", "gt", "--out", tmp_path / "exp",
                       "--workers", "1")
    assert code == EXIT_OK, err
    assert "geometry (1 missing of 1 shards)" in err and "export all (gt): annotations" in err
    images = json.loads((tmp_path / "exp" / "all_gt.json").read_text())["images"]
    # an image's dataset is its first source by name: lvis (1) < my_photos (6) < scans-v2.1 (7)
    assert {(im["dataset_name"], im["dataset_id"]) for im in images} == {("lvis", 1)}
    for im in images:
        assert (tmp_path / "exp" / "depth" / "all" / f"1_{im['id']}.npz").exists()

    for bad, why in (("", "empty"), ("a/b", "'/'"), ("x:y", "':'"), ("Coco", "'C'")):
        code, _, err = cli("ingest", "coco", "-w", ws.root, tiny / "coco.json", "--images", tiny, "--source", bad)
        assert code == EXIT_USAGE and "source name" in err and why in err, (bad, err)
    assert {r["source"]: r["dataset_id"] for r in ws.query("SELECT * FROM sources").to_pylist()} == table


def test_source_names_are_validated_in_the_row_models():
    from schemas import AnnotationRow, ImageSourceRow

    row = dict(annotation_id="x:1", image_id="x:1", shard=0, source_annotation_id="1", category_id="c",
               bbox_xyxy=[0, 0, 1, 1], area=1.0, ingest_batch="b")
    assert AnnotationRow(source="my_set-2", **row).source == "my_set-2"
    for bad in ("", "a/b", "x:y", "-x", "x" * 65):
        with pytest.raises(ValidationError, match="source name"):
            AnnotationRow(source=bad, **row)
    assert "source" in ImageSourceRow.model_fields


def test_assigned_ids_never_collide():
    from datagen.ingest.sources import KNOWN_DATASET_IDS, assign_dataset_id

    assert assign_dataset_id({}, "v3det") == KNOWN_DATASET_IDS["v3det"] == 3
    assert assign_dataset_id({}, "mine") == len(KNOWN_DATASET_IDS)
    assert assign_dataset_id({"mine": 6, "other": 9}, "third") == 10
    assert assign_dataset_id({"mine": 6}, "mine") == 6


def test_tables_and_lines_are_not_cut_when_piped(tmp_path):
    ws = make_toy_workspace(tmp_path / "ws", n_images=2, shard_size=2)
    p = subprocess.run([sys.executable, "-m", "datagen.cli", "sql", "-w", str(ws.root),
                        "SELECT repeat('x', 150) AS a_rather_long_column_name, 'end_of_row' AS t"],
                       capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert "x" * 150 in p.stdout and "end_of_row" in p.stdout and "a_rather_long_column_name" in p.stdout
    assert "…" not in p.stdout
    code, _, err = cli("ingest", "coco", "-w", ws.root, "missing.json", "--images", ".", "--source", "bad/name")
    assert code == EXIT_USAGE
    line = next(s for s in err.splitlines() if "source name" in s)
    assert "so no ':' or '/'" in line  # one line, not wrapped at 80 columns
