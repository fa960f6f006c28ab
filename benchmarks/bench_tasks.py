"""`tasks build` rendering throughput on a processed workspace (e.g. one `datagen demo` built).

    .venv/bin/python benchmarks/bench_tasks.py WS [--images-from val,test,human_pool] [--batch-size 50] [--gold 5]

Copies WS (``cp -a``: the stages stay up to date) into a temporary folder, draws ``human_pool`` from
the images val/test left when ``--images-from`` names it and the split is empty, then times
``datagen.human.build.build_tasks`` alone (rendering and writing the DIR and the tables) and prints
tasks, batches, PNG files and bytes, seconds and seconds per task. The copy is removed afterwards.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datagen.human.build import build_tasks  # noqa: E402
from datagen.sampling import sample_splits  # noqa: E402
from datagen.store import Workspace  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--images-from", default="val,test,human_pool")
    ap.add_argument("--batch-size", type=int, default=50)
    ap.add_argument("--gold", type=int, default=5)
    args = ap.parse_args(argv)
    splits = [s for s in args.images_from.split(",") if s]
    with tempfile.TemporaryDirectory(prefix="bench_tasks-") as tmp:
        root = Path(tmp) / "ws"
        subprocess.run(["cp", "-a", str(args.workspace), str(root)], check=True)
        ws = Workspace.open(root)
        if "human_pool" in splits:
            n = ws.query("SELECT count(*) AS n FROM splits WHERE split = 'human_pool'").to_pylist()[0]["n"]
            if not n:
                sample_splits(ws, ws.config(["sample.human_pool_images=100000"]), splits=("human_pool",))
        out = Path(tmp) / "dir"
        t0 = time.perf_counter()
        rep = build_tasks(ws, out, splits, batch_size=args.batch_size, gold=args.gold)
        dt = time.perf_counter() - t0
        pngs = list((out / "images").rglob("*.png"))
        n_tasks = rep.n_regular + rep.n_gold
        print(f"{len(rep.batches)} batches, {rep.n_regular} tasks + {rep.n_gold} gold, {len(pngs)} PNGs "
              f"({sum(p.stat().st_size for p in pngs) / 1e6:.1f} MB): {dt:.1f} s, {dt / n_tasks:.2f} s per task")
        shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
