"""Cross-source linking at ingest: N annotations of one image ingested as source `a`, then the same
objects (boxes moved by up to --jitter px) as source `b`, whose commit links each to its `a` twin by 2D
IoU >= ingest.link_iou. Reports, per N, the second ingest's seconds, the link step's seconds (the
commit's candidate search and matching, timed inside the ingest; wall and CPU of all threads, which a
busy host inflates less) and how many annotations it linked.

    .venv/bin/python benchmarks/bench_link.py [--sizes 20000 60000] [--categories 1] [--image 4000x3000]
        [--min-box 8 --max-box 160] [--jitter 2] [--workdir DIR]

Each size runs in a fresh spawned process and workspace. One image and one category is the worst case
for a search that compares every pair of boxes of an image and category.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's datagen, in spawned children too


def write_file(path: Path, boxes: np.ndarray, cats: np.ndarray, size: tuple[int, int]) -> None:
    w, h = size
    anns = [{"id": k + 1, "image_id": 1, "category_id": int(cats[k]), "bbox": [round(float(v), 2) for v in boxes[k]],
             "iscrowd": 0} for k in range(len(boxes))]
    d = {"images": [{"id": 1, "file_name": "big.png", "width": w, "height": h}], "annotations": anns,
         "categories": [{"id": c, "name": f"class_{c}"} for c in range(1, int(cats.max()) + 1)]}
    path.write_text(json.dumps(d))


def make_boxes(n: int, size: tuple[int, int], lo: float, hi: float, seed: int) -> np.ndarray:
    """COCO [x, y, w, h] boxes, log-uniform sides in [lo, hi] px, inside the image."""
    rng = np.random.default_rng(seed)
    wh = np.exp(rng.uniform(np.log(lo), np.log(hi), (n, 2)))
    xy = rng.uniform(0, 1, (n, 2)) * (np.array(size) - wh)
    return np.concatenate([xy, wh], axis=1)


def _child(root: str, n: int, args: dict, out: mp.Queue) -> None:
    from datagen.ingest import ingest_coco, transaction
    from datagen.store import Workspace

    root_p = Path(root)
    size = tuple(args["image"])
    images = root_p / "images"
    images.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((size[1], size[0], 3), np.uint8)).save(images / "big.png")
    rng = np.random.default_rng(1)
    boxes = make_boxes(n, size, args["min_box"], args["max_box"], seed=2)
    cats = rng.integers(1, args["categories"] + 1, n)
    moved = boxes.copy()
    moved[:, :2] += rng.uniform(-args["jitter"], args["jitter"], (n, 2))
    moved[:, :2] = np.clip(moved[:, :2], 0, np.array(size) - moved[:, 2:])
    write_file(root_p / "a.json", boxes, cats, size)
    write_file(root_p / "b.json", moved, cats, size)
    ws = Workspace.init(root_p / "ws")
    ingest_coco(ws, root_p / "a.json", images, "a")

    timed = {"link_s": 0.0, "link_cpu_s": 0.0}
    original = transaction.Transaction._link

    def link(self, con, link_iou):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return original(self, con, link_iou)
        finally:
            timed["link_s"] += time.perf_counter() - t0
            timed["link_cpu_s"] += time.process_time() - c0  # all of DuckDB's threads: less sensitive to load

    transaction.Transaction._link = link
    t0 = time.perf_counter()
    report = ingest_coco(ws, root_p / "b.json", images, "b")
    out.put({"annotations": n, "ingest_s": round(time.perf_counter() - t0, 2), "link_s": round(timed["link_s"], 2),
             "link_cpu_s": round(timed["link_cpu_s"], 2), "linked": report.annotations_linked,
             "added": report.annotations_added})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[20_000, 60_000])
    ap.add_argument("--categories", type=int, default=1)
    ap.add_argument("--image", type=lambda s: tuple(int(v) for v in s.split("x")), default=(4000, 3000))
    ap.add_argument("--min-box", type=float, default=8.0)
    ap.add_argument("--max-box", type=float, default=160.0)
    ap.add_argument("--jitter", type=float, default=2.0)
    ap.add_argument("--workdir", type=Path, default=None)
    a = ap.parse_args()
    args = {"categories": a.categories, "image": a.image, "min_box": a.min_box, "max_box": a.max_box,
            "jitter": a.jitter}
    base = Path(a.workdir or tempfile.mkdtemp(prefix="bench_link_"))
    ctx = mp.get_context("spawn")
    print(f"one {a.image[0]}x{a.image[1]} image, {a.categories} categories, boxes {a.min_box:g}-{a.max_box:g} px, "
          f"jitter {a.jitter:g} px")
    try:
        for n in a.sizes:
            root = base / f"n{n}"
            shutil.rmtree(root, ignore_errors=True)
            q: mp.Queue = ctx.Queue()
            p = ctx.Process(target=_child, args=(str(root), n, args, q))
            p.start()
            r = q.get()
            p.join()
            print(f"{r['annotations']:>8} annotations: second ingest {r['ingest_s']:7.2f} s, link {r['link_s']:7.2f} s "
                  f"(CPU {r['link_cpu_s']:.2f} s), {r['linked']} linked of {r['added']}")
            sys.stdout.flush()
    finally:
        if a.workdir is None:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
