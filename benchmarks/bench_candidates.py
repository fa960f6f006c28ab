"""Per-object time of the CPU lifting path on synthetic scenes, beside the baseline.

    .venv/bin/python benchmarks/bench_candidates.py [--scenes 12] [--seed 3] [--box-only] [--repeat 3]

Synthesizes `--preset eval` scenes, ingests them and runs the geometry stage, then times each step
of the CPU path for every object in one process with one BLAS thread (so "per core"):
points (extraction + cleaning + anchors) → ransac_pca fit → translate → rotate → rules, and the
tight_pca_baseline and mesh_complete fits for reference. Each step runs ``--repeat`` times per object and the fastest
run counts, as timeit does: on a shared host single runs of the same code varied by 1.5x between
invocations. Prints median and p90 ms per object per step, the whole
path's median, objects/s per core, and the ratio of the whole path to the baseline.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

from datagen.engine.contract import rng_for  # noqa: E402
from datagen.engine.runner import run_stages  # noqa: E402
from datagen.filters.rules import evaluate_rules  # noqa: E402
from datagen.geometry.boxes import canonicalize  # noqa: E402
from datagen.ingest import ingest_coco, ingest_omni3d  # noqa: E402
from datagen.lifting import extract_object_points, fit_ransac_pca, fit_tight_pca_baseline  # noqa: E402
from datagen.lifting.context import load_image_context, outline_shape  # noqa: E402
from datagen.lifting.mesh_complete import fit_mesh_complete, view_evidence  # noqa: E402
from datagen.lifting.rotate import optimize_rotation  # noqa: E402
from datagen.lifting.translate import optimize_translation  # noqa: E402
from datagen.store import Workspace  # noqa: E402
from datagen.synth import generate_scenes  # noqa: E402


def _timed(repeat: int, run):
    """(run()'s result, the fastest of ``repeat`` calls in s). Each call does the same work: the
    steps draw from rngs that ``run`` seeds afresh."""
    best, out = float("inf"), None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = run()
        best = min(best, time.perf_counter() - t0)
    return out, best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--box-only", action="store_true", help="withhold masks")
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs of each step per object; the fastest counts (filters out a shared host's noise)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        generate_scenes(tmp / "synth", args.scenes, args.seed, preset="eval")
        ws = Workspace.init(tmp / "ws")
        ingest_omni3d(ws, tmp / "synth" / "omni3d.json", tmp / "synth", depth_dir=tmp / "synth" / "depth",
                      source="synth")
        ingest_coco(ws, tmp / "synth" / "coco.json", tmp / "synth", source="synth", no_masks=args.box_only)
        run_stages(ws, ["geometry"], workers=1)
        cfg = ws.config()
        c_cfg, t_cfg, r_cfg, rules_cfg = cfg["candidates"], cfg["translate"], cfg["rotate"], cfg["rules"]
        images = {r["image_id"]: r for r in ws.read("images").to_pylist()}
        geometry = {r["image_id"]: r for r in ws.read("geometry").to_pylist()}
        objects = ws.query("SELECT * FROM objects ORDER BY annotation_id").to_pylist()
        if args.box_only:
            for o in objects:
                o["mask_rle"] = None
        by_image: dict[str, list[dict]] = {}
        for o in objects:
            by_image.setdefault(o["image_id"], []).append(o)
        times: dict[str, list[float]] = {k: [] for k in ("points", "fit", "translate", "rotate", "rules", "baseline",
                                                          "mesh_complete")}
        rule_rows = []
        for image_id, objs in by_image.items():
            ctx = load_image_context(ws, images[image_id], geometry[image_id], objs)
            size = (ctx.geometry["working_width"], ctx.geometry["working_height"])
            for o in objs:
                aid = o["annotation_id"]
                others = [m for k, m in ctx.masks.items() if k != aid and m is not None]
                # Each closure runs at once, inside this iteration, so the loop variables are current.
                try:
                    pts, t_points = _timed(args.repeat, lambda: extract_object_points(
                        ctx.depth_m, ctx.K, ctx.boxes[aid], ctx.masks[aid], others,  # noqa: B023
                        c_cfg.points, rng_for(0, aid), gravity=ctx.gravity, floor=ctx.floor,  # noqa: B023
                        other_boxes=[b for k, b in ctx.boxes.items() if k != aid]))  # noqa: B023
                except ValueError:
                    continue
                fit, t_fit = _timed(args.repeat, lambda: fit_ransac_pca(
                    pts, ctx.gravity, c_cfg.ransac_pca, rng_for(0, aid + "|r"), floor=ctx.floor))  # noqa: B023
                shape = outline_shape({"diagnostics": fit.diagnostics})  # as the refinement stages do
                tr, t_tr = _timed(args.repeat, lambda: optimize_translation(
                    fit.center, fit.dimensions, fit.R, pts.anchors, pts.points, ctx.boxes[aid],  # noqa: B023
                    ctx.K, size, t_cfg, shape))  # noqa: B023
                ro, t_ro = _timed(args.repeat, lambda: optimize_rotation(
                    tr.center, fit.dimensions, fit.R, pts.anchors, pts.points, ctx.boxes[aid],  # noqa: B023
                    ctx.K, ctx.gravity, r_cfg, t_cfg, size, shape))  # noqa: B023
                _, t_base = _timed(args.repeat, lambda: fit_tight_pca_baseline(
                    ctx.depth_m, ctx.K, ctx.boxes[aid], c_cfg.tight_pca_baseline, ctx.gravity))  # noqa: B023
                ev = view_evidence(ctx.depth_m, ctx.K, ctx.boxes[aid], ctx.masks[aid],  # noqa: B023
                                   c_cfg.mesh_complete.claim_dilate_px)
                _, t_mc = _timed(args.repeat, lambda: fit_mesh_complete(
                    pts, ctx.gravity, ev, c_cfg.mesh_complete, rng_for(0, aid + "|m"), floor=ctx.floor))  # noqa: B023
                times["mesh_complete"].append(t_mc * 1000)
                d, R = canonicalize(ro.dimensions, ro.R)
                rule_rows.append({
                    "candidate_id": aid, "annotation_id": aid, "image_id": image_id, "generator": "ransac_pca",
                    "occlusion_ratio": pts.occlusion_ratio, "center_cam": ro.center.tolist(),
                    "dimensions": d.tolist(), "R_cam": R.tolist(), "bbox_xyxy": o["bbox_xyxy"],
                    "width": images[image_id]["width"], "height": images[image_id]["height"],
                    "K_px": ctx.K.tolist(), "working_width": size[0], "working_height": size[1],
                })
                for k, dt in zip(("points", "fit", "translate", "rotate", "baseline"),
                                 (t_points, t_fit, t_tr, t_ro, t_base), strict=True):
                    times[k].append(dt * 1000)
        t0 = time.perf_counter()
        evaluate_rules(pa.Table.from_pylist(rule_rows), rules_cfg)
        rules_ms = (time.perf_counter() - t0) * 1000 / max(1, len(rule_rows))
        times["rules"] = [rules_ms] * len(rule_rows)
    n = len(rule_rows)
    path = np.sum([times[k] for k in ("points", "fit", "translate", "rotate", "rules")], axis=0)
    base = np.asarray(times["baseline"])
    print(f"objects: {n} ({'box-only' if args.box_only else 'masks'}), {args.scenes} eval scenes, one core")
    print(f"{'step':<12}{'median ms':>10}{'p90 ms':>10}")
    for k in ("points", "fit", "translate", "rotate", "rules", "baseline", "mesh_complete"):
        v = np.asarray(times[k])
        print(f"{k:<12}{np.median(v):>10.2f}{np.percentile(v, 90):>10.2f}")
    print(f"{'whole path':<12}{np.median(path):>10.2f}{np.percentile(path, 90):>10.2f}")
    print(f"objects/s per core: {1000.0 / np.mean(path):.1f} (baseline fit alone: {1000.0 / np.mean(base):.1f})")
    print(f"whole path / baseline median time: {np.median(path) / np.median(base):.2f}x")


if __name__ == "__main__":
    main()
