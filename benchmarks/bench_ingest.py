"""Ingest throughput and peak memory on COCO-format files of 250K and 1M annotations.

Both files annotate the same ~20K tiny distinct PNG images (written once), so the only thing that
grows is the annotation count: streaming ingest should keep peak RSS flat. Each ingest runs in a
fresh spawned process (fresh workspace) whose own peak RSS (ru_maxrss) is reported.

    .venv/bin/python benchmarks/bench_ingest.py [--images 20000] [--sizes 250000 1000000] [--workdir DIR]

Goal: peak RSS under 4 GB, and the 1M run within 300 MB of the 250K run.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

IMG = 16  # image side in pixels


def write_images(images_dir: Path, n: int) -> None:
    """n distinct 16x16 PNGs (random pixels: distinct file identities)."""
    images_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        Image.fromarray(rng.integers(0, 255, (IMG, IMG, 3), dtype=np.uint8)).save(images_dir / f"{i:08d}.png")


def write_coco(path: Path, n_images: int, n_annotations: int, seed: int = 1) -> None:
    """A COCO-format file written piecewise (never the whole dict in memory); 30% of the boxes
    carry a small polygon, categories come last as COCO puts them."""
    rng = np.random.default_rng(seed)
    image_ids = rng.integers(0, n_images, n_annotations)
    xy = rng.uniform(0, IMG / 2, (n_annotations, 2)).round(2)
    wh = rng.uniform(1, IMG / 2, (n_annotations, 2)).round(2)
    cats = rng.integers(1, 81, n_annotations)
    poly = rng.random(n_annotations) < 0.3
    with open(path, "w") as f:
        f.write('{"info": {"description": "bench"}, "images": [')
        f.write(
            ", ".join(
                json.dumps({"id": i, "file_name": f"{i:08d}.png", "width": IMG, "height": IMG})
                for i in range(n_images)
            )
        )
        f.write('], "annotations": [')
        for k in range(n_annotations):
            x, y = xy[k]
            w, h = wh[k]
            ann = {
                "id": k + 1,
                "image_id": int(image_ids[k]),
                "category_id": int(cats[k]),
                "bbox": [float(x), float(y), float(w), float(h)],
                "area": float(w * h),
                "iscrowd": 0,
            }
            if poly[k]:
                ann["segmentation"] = [
                    [float(x), float(y), float(x + w), float(y), float(x + w), float(y + h)]
                ]
            f.write(("" if k == 0 else ", ") + json.dumps(ann))
        f.write('], "categories": [')
        f.write(", ".join(json.dumps({"id": c, "name": f"class_{c}"}) for c in range(1, 81)))
        f.write("]}")


def _child(ws_root: str, ann: str, images: str, out: mp.Queue) -> None:
    from datagen.ingest import ingest_coco
    from datagen.store import Workspace

    ws = Workspace.init(ws_root)
    t0 = time.perf_counter()
    report = ingest_coco(ws, Path(ann), Path(images), "coco")
    seconds = time.perf_counter() - t0
    out.put(
        {
            "annotations": report.annotations_added,
            "images": report.images_added,
            "skipped": report.rows_skipped,
            "seconds": seconds,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "sampled_peak_mb": report.peak_rss_mb,
        }
    )


def run_ingest(ws_root: Path, ann: Path, images: Path) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(str(ws_root), str(ann), str(images), q))
    p.start()
    result = q.get()
    p.join()
    if p.exitcode:
        raise RuntimeError(f"ingest child exited with {p.exitcode}")
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=20_000)
    ap.add_argument("--sizes", type=int, nargs="+", default=[250_000, 1_000_000])
    ap.add_argument("--workdir", type=Path, default=None, help="keep inputs and workspaces here")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_ingest_"))
    work.mkdir(parents=True, exist_ok=True)
    images = work / "images"
    try:
        t0 = time.perf_counter()
        if not images.exists() or len(list(images.iterdir())) != args.images:
            write_images(images, args.images)
        print(f"{args.images} images ready in {time.perf_counter() - t0:.1f} s", flush=True)
        results = {}
        for n in args.sizes:
            ann = work / f"coco_{n}.json"
            if not ann.exists():
                t0 = time.perf_counter()
                write_coco(ann, args.images, n)
                mb = ann.stat().st_size / 2**20
                print(f"wrote {ann.name} ({mb:.0f} MB) in {time.perf_counter() - t0:.1f} s", flush=True)
            ws_root = work / f"ws_{n}"
            shutil.rmtree(ws_root, ignore_errors=True)
            r = run_ingest(ws_root, ann, images)
            results[n] = r
            print(
                f"{n:>9} annotations: {r['annotations']} added, {r['images']} images, "
                f"{r['skipped']} skipped, "
                f"{r['seconds']:.1f} s = {r['annotations'] / r['seconds']:,.0f} annotations/s, "
                f"peak RSS {r['peak_rss_mb']:.0f} MB (sampled during ingest {r['sampled_peak_mb']:.0f} MB)",
                flush=True,
            )
        if len(results) >= 2:
            small, large = min(results), max(results)
            diff = results[large]["peak_rss_mb"] - results[small]["peak_rss_mb"]
            peak = max(r["peak_rss_mb"] for r in results.values())
            print(f"peak RSS difference {large} vs {small}: {diff:+.0f} MB (goal: within 300 MB)")
            print(f"max peak RSS {peak:.0f} MB (goal: under 4096 MB)")
            ok = diff <= 300 and peak < 4096
            print("goals met" if ok else "GOALS NOT MET")
            return 0 if ok else 1
        return 0
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
