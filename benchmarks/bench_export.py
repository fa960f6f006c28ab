"""Export throughput and memory at scale: 1M images / 4M annotations, Omni3D JSON, --no-depth.

    .venv/bin/python benchmarks/bench_export.py [--images 1000000] [--per-image 4] [--split all] [--reference]

Builds a workspace of generated rows (images, annotations, geometry, rotated candidates, policy
selections; written with pyarrow, not timed), then runs `export_split(..., depth=False)` in a child
process and prints seconds, annotations/s, peak RSS and the output size. Checks free disk first
(the JSON of 4M annotations is ~6 GB). ``--reference`` also runs the per-row exporter this one
replaced (tests/export_reference.py, main af69c18) on the same workspace, checks that both files
are byte-identical and prints the speed ratio (the figure that holds across hosts; the reference
took ~600 s at 4M annotations, so use a smaller ``--images`` with it).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datagen.store import Workspace  # noqa: E402
from schemas import (  # noqa: E402
    AnnotationRow,
    GeometryRow,
    ImageRow,
    ImageSourceRow,
    RotatedCandidateRow,
    SelectionPolicyRow,
    columns_to_table,
)

CHUNK = 250_000


def _fixed(values: np.ndarray, n: int) -> pa.Array:
    flat = pa.array(values.reshape(-1), pa.float64())
    return pa.FixedSizeListArray.from_arrays(flat, n)


def _mat3(values: np.ndarray) -> pa.Array:
    rows = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float64()), 3)
    return pa.FixedSizeListArray.from_arrays(rows, 3)


def build(ws: Workspace, n_images: int, per_image: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    W, H = 640, 480
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    for start in range(0, n_images, CHUNK):
        n = min(CHUNK, n_images - start)
        idx = np.arange(start, start + n)
        ids = pa.array([f"coco:{i}" for i in idx])
        shard = idx // 256
        ws.write_part("images", f"ingest-bench-{start // CHUNK}.parquet", columns_to_table(ImageRow, {
            "image_id": ids, "file_key": pa.array([f"k{i}" for i in idx]),
            "file_path": pa.array([f"/data/coco/{i:012d}.jpg" for i in idx]), "width": np.full(n, W),
            "height": np.full(n, H), "shard": shard, "ingest_batch": pa.array(["bench"] * n),
            "exif_focal_px": pa.nulls(n, pa.float64()), "scene": pa.nulls(n, pa.string())}))
        ws.write_part("image_sources", f"ingest-bench-{start // CHUNK}.parquet", columns_to_table(ImageSourceRow, {
            "image_id": ids, "source": pa.array(["coco"] * n), "source_image_id": pa.array([str(i) for i in idx]),
            "split": pa.array(["train"] * n), "file_name": pa.array([f"{i:012d}.jpg" for i in idx]),
            "not_exhaustive_category_ids": pa.array([[]] * n, pa.list_(pa.string())),
            "neg_category_ids": pa.array([[]] * n, pa.list_(pa.string())),
            "K_px": pa.nulls(n, ImageSourceRow_K()), "gravity_cam": pa.nulls(n, ImageSourceRow_g()),
            "depth_path": pa.nulls(n, pa.string()), "depth_scale": pa.nulls(n, pa.float64()), "shard": shard,
            "ingest_batch": pa.array(["bench"] * n)}))
        ws.write_part("geometry", f"geometry-bench{start // CHUNK}.parquet", columns_to_table(GeometryRow, {
            "image_id": ids, "shard": shard, "depth_artifact": pa.array(["artifacts/depth/x.npy"] * n),
            "depth_backend": pa.array(["sensor"] * n), "working_width": np.full(n, W),
            "working_height": np.full(n, H), "working_scale": np.ones(n), "K_px": _mat3(np.tile(K, (n, 1, 1))),
            "K_source": pa.array(["dataset"] * n), "gravity_cam": _fixed(np.tile([0.0, 1.0, 0.0], (n, 1)), 3),
            "gravity_source": pa.array(["dataset"] * n), "gravity_inliers": pa.nulls(n, pa.int64()),
            "floor_normal": pa.nulls(n, pa.list_(pa.float64(), 3)), "floor_offset_m": pa.nulls(n, pa.float64()),
            "valid_depth_share": np.ones(n)}))
        m = n * per_image
        a_img = np.repeat(idx, per_image)
        a_idx = np.arange(start * per_image, start * per_image + m)
        a_ids = pa.array([f"coco:a{i}" for i in a_idx])
        z = rng.uniform(2, 30, m)
        dims = rng.uniform(0.3, 2.0, (m, 3))
        center = np.stack([rng.uniform(-2, 2, m), rng.uniform(-0.5, 0.5, m), z], 1)
        cx, cy = 319.5 + 500 * center[:, 0] / z, 239.5 + 500 * center[:, 1] / z
        half = 250 * dims.max(1) / z
        box = np.stack([cx - half, cy - half, cx + half, cy + half], 1).clip(0, [W - 1, H - 1, W - 1, H - 1])
        cats = pa.array([f"category {c}" for c in rng.integers(0, 2000, m)])
        ws.write_part("annotations", f"ingest-bench-{start // CHUNK}.parquet", columns_to_table(AnnotationRow, {
            "annotation_id": a_ids, "image_id": pa.array([f"coco:{i}" for i in a_img]), "shard": a_img // 256,
            "source": pa.array(["coco"] * m), "source_annotation_id": pa.array([str(i) for i in a_idx]),
            "category_id": cats, "bbox_xyxy": _fixed(box, 4), "area": (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]),
            "iscrowd": np.zeros(m, bool), "mask_rle": pa.nulls(m, pa.string()), "link_to": pa.nulls(m, pa.string()),
            "gt_box3d": pa.nulls(m, AnnotationRow_gt()), "ingest_batch": pa.array(["bench"] * m)}))
        cand_ids = pa.array([f"coco:a{i}|ransac_pca" for i in a_idx])
        R = np.tile(np.eye(3), (m, 1, 1))
        ws.write_part("candidates_rotated", f"rotate-bench{start // CHUNK}.parquet", columns_to_table(
            RotatedCandidateRow, {
                "candidate_id": cand_ids, "annotation_id": a_ids, "image_id": pa.array([f"coco:{i}" for i in a_img]),
                "shard": a_img // 256, "generator": pa.array(["ransac_pca"] * m), "step": pa.array(["rotated"] * m),
                "center_cam": _fixed(center, 3), "dimensions": _fixed(dims, 3), "R_cam": _mat3(R),
                "n_points": rng.integers(50, 5000, m), "occlusion_ratio": rng.uniform(0, 0.3, m),
                "loss": rng.uniform(0, 1, m), "method": pa.array(["optimised"] * m), "iou2d": rng.uniform(0.4, 1, m),
                "diagnostics": pa.array([[]] * m, pa.map_(pa.string(), pa.float64()))}))
        ws.write_part("selections_policy", f"select-bench{start // CHUNK}.parquet", columns_to_table(
            SelectionPolicyRow, {
            "annotation_id": a_ids, "candidate_id": cand_ids, "method": pa.array(["policy"] * m),
            "quality": pa.nulls(m, pa.string()), "reasons": pa.array([[]] * m, pa.list_(pa.string()))}))


def ImageSourceRow_K():  # noqa: N802
    from schemas import arrow_schema

    return arrow_schema(ImageSourceRow).field("K_px").type


def ImageSourceRow_g():  # noqa: N802
    from schemas import arrow_schema

    return arrow_schema(ImageSourceRow).field("gravity_cam").type


def AnnotationRow_gt():  # noqa: N802
    from schemas import arrow_schema

    return arrow_schema(AnnotationRow).field("gt_box3d").type


def _export(root: str, out: str, split: str, q, which: str = "columnar") -> None:
    if which == "reference":
        from tests.export_reference import export_split
    else:
        from datagen.export.omni3d import export_split

    t0 = time.perf_counter()
    rep = export_split(Workspace.open(root), split, Path(out), depth=False)
    q.put((time.perf_counter() - t0, rep.images, rep.annotations,
           resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))


def _same_bytes(a: Path, b: Path, block: int = 1 << 24) -> bool:
    if a.stat().st_size != b.stat().st_size:
        return False
    with open(a, "rb") as fa, open(b, "rb") as fb:
        while True:
            x, y = fa.read(block), fb.read(block)
            if x != y:
                return False
            if not x:
                return True


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=1_000_000)
    ap.add_argument("--per-image", type=int, default=4)
    ap.add_argument("--split", default="all")
    ap.add_argument("--dir", default=None, help="work folder (default: a temp dir)")
    ap.add_argument("--reference", action="store_true",
                    help="also run the per-row exporter it replaced; compare bytes and speed")
    args = ap.parse_args()
    base = Path(args.dir or tempfile.mkdtemp(prefix="bench_export_"))
    need_gb = args.images * args.per_image * 1.8e-6 + 2
    free_gb = shutil.disk_usage(base).free / 1e9
    if free_gb < need_gb:
        sys.exit(f"need ~{need_gb:.0f} GB free in {base}, have {free_gb:.0f} GB")
    try:
        ws = Workspace.init(base / "ws")
        t0 = time.perf_counter()
        build(ws, args.images, args.per_image)
        print(f"generated {args.images} images / {args.images * args.per_image} annotations in "
              f"{time.perf_counter() - t0:.0f} s (not timed below)")
        results = {}
        for which in ("columnar", "reference") if args.reference else ("columnar",):
            q = mp.get_context("spawn").Queue()
            out = base / f"out-{which}"
            p = mp.get_context("spawn").Process(target=_export, args=(str(ws.root), str(out), args.split, q, which))
            p.start()
            secs, n_img, n_ann, rss = q.get()
            p.join()
            size = sum(f.stat().st_size for f in out.glob("*.json")) / 1e9
            results[which] = secs
            print(f"{which}: export --split {args.split} --no-depth: {n_img} images, {n_ann} annotations in "
                  f"{secs:.1f} s ({n_ann / secs:,.0f} annotations/s), peak RSS {rss:,.0f} MB, output {size:.2f} GB",
                  flush=True)
        if args.reference:
            name = f"{args.split}.json"
            same = _same_bytes(base / "out-columnar" / name, base / "out-reference" / name)
            print(f"columnar / reference: {results['reference'] / results['columnar']:.1f}x faster, "
                  f"output {'byte-identical' if same else 'DIFFERENT'}")
    finally:
        if not args.dir:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
