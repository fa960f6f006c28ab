"""What a user pays per annotation: ingest -> rules through the real CLI and engine, beside the baseline.

    .venv/bin/python benchmarks/bench_pipeline.py [--scenes 50] [--seed 7] [--workers 1] [--masks]
        [--set KEY=VALUE ...] [--dir DIR] [--compare-src DIR [--compare-first]]

    # the issue's "done when" figure, before/after: 12 eval scenes, the tree before the change beside
    git archive <commit> | tar -x -C /tmp/before
    .venv/bin/python benchmarks/bench_pipeline.py --scenes 12 --seed 7 --compare-src /tmp/before

Synthesizes `--preset eval` scenes (`datagen synth`, not timed), then runs, each as its own CLI
process: `datagen init`, `datagen ingest coco --no-masks` and `datagen ingest omni3d --no-masks` (the
demo's two ingests; `--masks` keeps the masks), and `datagen run --until rules --workers N`. Prints,
per stage, the seconds the engine recorded (`stage_runs.seconds`: stage set-up, reading, processing,
writing, per shard) as ms per annotation, and their sum from candidates through rules — the issue's
figure. Fixed costs are shown apart: the CLI's start (interpreter + imports, `datagen --help`), the
run's wall time outside the recorded shards (planning, the process pool, catalog refresh), and per
stage what a fresh worker pays before its first item, measured in its own process on the finished
workspace: imports, opening the workspace and its config, the stage's set-up, and reading (opening the
Parquet parts of) one shard's inputs; with >= 3 shards also the intercept of a least-squares fit of
shard seconds against the shard's annotations.

Beside it, in the same process and on the same objects, `tight_pca_baseline` is fitted (one BLAS
thread; fastest of 3 per object): the ratio pipeline / baseline is what holds across hosts.
``--compare-src DIR`` runs the same commands with another source tree's CLI (e.g. `git archive` of the
commit before a change) on the same scenes, after this tree's, prints both, the ratio, and whether the
two runs wrote the same candidate, rule and error rows (all columns but run times). The
default config's generators run (ransac_pca, prior_fit, mesh_complete; the evaluation-only baseline
is not among them outside `datagen demo` / the tests' workspaces).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STAGES = ("ingest", "superres", "geometry", "candidates", "translate", "rotate", "rules")
SUMMED = ("candidates", "translate", "rotate", "rules")  # the done-when sum


def _cli(*args: str, src: Path = ROOT) -> float:
    """Run `python -m datagen.cli ARGS` from source tree ``src``; its wall time in s."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "datagen.cli", *args], cwd=src, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"datagen {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


_FIXED_PROBE = r"""
import sys, time
t0 = time.perf_counter()
import datagen.cli  # noqa: F401 - what a worker imports
from datagen.engine.contract import get_stage
from datagen.store import Workspace
t1 = time.perf_counter()
ws = Workspace.open(sys.argv[1])
config = ws.config()
t2 = time.perf_counter()
stage = get_stage(sys.argv[2])()
if stage.kind == "shard":
    stage.ws = ws
    stage.setup(config)
t3 = time.perf_counter()
inputs = {t: ws.read_shard(t, int(sys.argv[3])) if stage.kind == "shard" else ws.query(f"SELECT * FROM {t}")
          for t in stage.inputs}
t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, t4 - t3)
"""


def _fixed_costs(ws_dir: Path, stage: str, shard: int, src: Path) -> list[float]:
    """(imports, workspace + config, stage set-up, reading one shard's inputs) s of a fresh process."""
    proc = subprocess.run([sys.executable, "-c", _FIXED_PROBE, str(ws_dir), stage, str(shard)], cwd=src,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        return [float("nan")] * 4
    return [float(x) for x in proc.stdout.split()[-4:]]


_COMPARED = {"candidates_raw": "candidate_id", "candidates_translated": "candidate_id",
             "candidates_rotated": "candidate_id", "filter_results": None, "errors": None}


def _rows(ws) -> dict[str, list]:
    """The rows the lifting and the rules wrote, sorted, for comparing two runs."""
    out = {}
    for table in _COMPARED:
        rows = ws.read(table).to_pylist()
        out[table] = sorted(repr(sorted(r.items())) for r in rows)
    return out


def _baseline_ms(ws) -> tuple[float, int]:
    """Median ms per object of fit_tight_pca_baseline over the workspace's objects (fastest of 3 each)."""
    from datagen.lifting import fit_tight_pca_baseline
    from datagen.lifting.context import load_image_context

    cfg = ws.config()["candidates"].tight_pca_baseline
    images = {r["image_id"]: r for r in ws.read("images").to_pylist()}
    geometry = {r["image_id"]: r for r in ws.read("geometry").to_pylist()}
    by_image: dict[str, list[dict]] = {}
    for o in ws.query("SELECT * FROM objects ORDER BY annotation_id").to_pylist():
        by_image.setdefault(o["image_id"], []).append(o)
    times = []
    for image_id, objs in by_image.items():
        ctx = load_image_context(ws, images[image_id], geometry[image_id], objs)
        for box in ctx.boxes.values():
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                try:
                    fit_tight_pca_baseline(ctx.depth_m, ctx.K, box, cfg, ctx.gravity)
                except ValueError:
                    pass  # no usable depth in the box: the baseline is timed all the same
                best = min(best, time.perf_counter() - t0)
            times.append(best)
    return 1000 * float(np.median(times)), len(times)


def _pipeline(args, synth: Path, ws_dir: Path, src: Path) -> tuple[float, dict[str, list]]:
    """init, ingest and run through rules with ``src``'s CLI; print the per-stage figures. Returns (ms per
    annotation of candidates..rules, the rows written)."""
    shutil.rmtree(ws_dir, ignore_errors=True)
    start_s = min(_cli("--help", src=src) for _ in range(3))
    sets = [x for s in args.sets for x in ("--set", s)]
    masks = [] if args.masks else ["--no-masks"]
    walls = {"init": _cli("init", str(ws_dir), *sets, src=src)}
    walls["ingest coco"] = _cli("ingest", "coco", "-w", str(ws_dir), str(synth / "coco.json"), "--images",
                                str(synth), "--source", "synth", *masks, src=src)
    walls["ingest omni3d"] = _cli("ingest", "omni3d", "-w", str(ws_dir), str(synth / "omni3d.json"), "--images",
                                  str(synth), "--depth", str(synth / "depth"), *masks, src=src)
    walls["run"] = _cli("run", "-w", str(ws_dir), "--until", "rules", "--workers", str(args.workers), src=src)

    from datagen.store import Workspace

    ws = Workspace.open(ws_dir)
    n_ann = ws.query("SELECT count(*) AS n FROM objects").to_pylist()[0]["n"]
    runs = ws.query("SELECT stage, shard, seconds FROM stage_runs WHERE status = 'ok'").to_pylist()
    per_shard = {r["image_shard"]: r["n"] for r in ws.query(
        "SELECT i.shard AS image_shard, count(*) AS n FROM objects o JOIN images i USING (image_id) "
        "GROUP BY i.shard").to_pylist()}
    gens = ws.config()["candidates"].generators
    print(f"{n_ann} annotations ({'masks' if args.masks else 'box-only'}), {args.scenes} scenes seed {args.seed}, "
          f"--workers {args.workers}, generators {', '.join(gens)}")
    print(f"{'stage':<12}{'shards':>7}{'s':>9}{'ms/ann':>9}{'intercept s':>13}   fixed s of a fresh worker: "
          f"imports + workspace/config + set-up + reading one shard = total")
    recorded = summed = 0.0
    first_shard = min((r["shard"] for r in runs if r["shard"] >= 0), default=0)
    for stage in sorted({r["stage"] for r in runs}, key=lambda s: (STAGES.index(s) if s in STAGES else 99, s)):
        rows = [r for r in runs if r["stage"] == stage]
        secs = sum(r["seconds"] for r in rows)
        recorded += secs
        if stage in SUMMED:
            summed += secs
        fixed = ""
        xs = np.array([per_shard.get(r["shard"], 0) for r in rows if r["shard"] >= 0], dtype=float)
        ys = np.array([r["seconds"] for r in rows if r["shard"] >= 0])
        if len(xs) >= 3 and np.ptp(xs) > 0:
            fixed = f"{np.polyfit(xs, ys, 1)[1]:.3f}"  # intercept: seconds of a shard with no annotation
        fc = ""
        if stage in SUMMED:
            parts = _fixed_costs(ws_dir, stage, first_shard, src)
            fc = " + ".join(f"{x:.2f}" for x in parts) + f" = {sum(parts):.2f}"
        print(f"{stage:<12}{len(rows):>7}{secs:>9.2f}{1000 * secs / n_ann:>9.1f}{fixed:>13}   {fc}")
    print(f"candidates..rules (stage_runs.seconds, fixed costs included): {1000 * summed / n_ann:.1f} "
          f"ms/annotation ({summed:.1f} s)")
    print(f"fixed: CLI start {start_s:.2f} s per process; `datagen run` wall {walls['run']:.1f} s, of which "
          f"{walls['run'] - recorded:.1f} s outside recorded shards; ingest walls "
          f"{walls['ingest coco']:.1f} + {walls['ingest omni3d']:.1f} s")
    base_ms, n_obj = _baseline_ms(ws)
    print(f"tight_pca_baseline fit in this process: {base_ms:.2f} ms/object (median of {n_obj}); "
          f"candidates..rules / baseline = {1000 * summed / n_ann / base_ms:.1f}x", flush=True)
    return 1000 * summed / n_ann, _rows(ws)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=50, help="--preset eval scenes (~6 objects each)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--masks", action="store_true", help="keep the masks (default: box-only, --no-masks)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE for the run")
    ap.add_argument("--dir", default=None, help="work folder (kept; default: a temp dir, removed)")
    ap.add_argument("--compare-src", default=None, help="another source tree to run the same commands with")
    ap.add_argument("--compare-first", action="store_true",
                    help="run the compared tree first (alternate the order between runs: the host drifts)")
    args = ap.parse_args()
    base = Path(args.dir or tempfile.mkdtemp(prefix="bench_pipeline_"))
    base.mkdir(parents=True, exist_ok=True)
    try:
        synth = base / "synth"
        if not (synth / "omni3d.json").exists():
            _cli("synth", str(synth), "--scenes", str(args.scenes), "--seed", str(args.seed), "--preset", "eval")
        trees = [ROOT] + ([Path(args.compare_src).resolve()] if args.compare_src else [])
        order = list(range(len(trees)))[::-1] if args.compare_first else list(range(len(trees)))
        results: list = [None] * len(trees)
        for i in order:
            print(f"== source tree {trees[i]}", flush=True)
            results[i] = _pipeline(args, synth, base / f"ws{i}", trees[i])
        if len(results) == 2:
            (ms, rows), (ms_b, rows_b) = results
            same = [t for t in _COMPARED if rows[t] == rows_b[t]]
            diff = [t for t in _COMPARED if t not in same]
            print(f"this tree / compared tree: {ms:.1f} / {ms_b:.1f} ms per annotation = {ms_b / ms:.2f}x faster; "
                  f"rows {'identical' if not diff else 'DIFFERENT in ' + ', '.join(diff)} "
                  f"({', '.join(f'{t} {len(rows[t])}' for t in _COMPARED)})")
    finally:
        if not args.dir:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
