"""Super-resolution backends: speed, and what they give back to the lifting on low-resolution images.

    .venv/bin/python benchmarks/bench_superres.py [--scenes 6] [--seed 7] [--factor 4]
        [--backends none,lanczos,realesrgan,invsr] [--repeat 2] [--speed-size 160x120]

1. Speed: each ready backend upscales a synthetic ``--preset eval`` render, area-downscaled to
   ``--speed-size``, by ``--factor`` (setup not counted; the median of ``--repeat`` runs). Prints
   seconds per output megapixel and per input megapixel. realesrgan runs on the CPU (``device = cpu``)
   unless ``--realesrgan-device`` says otherwise.
2. Lifting: ``--scenes`` eval scenes at 640 x 480 (full resolution) and the same scenes downscaled by
   ``--factor`` (images by area averaging, sensor depth by nearest neighbour, K, 2D boxes and masks to
   match). Each backend brings the low-resolution set back up by ``--factor`` in stage ``superres``;
   every workspace runs up to ``rotate`` (sensor depth, dataset K and gravity: the CPU path). Prints the
   median 3D IoU of the refined ``ransac_pca`` box (``final_candidates``) against the full-resolution
   run's box of the same annotation, and against the ground truth, over annotations both runs have.

Backends that are not ready here are reported as such (``datagen backends list`` says why).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

# This checkout's code (and its entry points), not whichever datagen the environment installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from datagen.config import Config
from datagen.engine.planner import until_closure
from datagen.engine.runner import run_stages
from datagen.geometry.camera import resize_nearest, scale_boxes_xyxy, scale_intrinsics
from datagen.geometry.iou import iou_3d
from datagen.ingest import ingest_omni3d
from datagen.ingest.masks import decode_mask, segmentation_to_rle
from datagen.lifting.superres import NONE
from datagen.models.base import BackendState
from datagen.models.registry import backends, get_backend
from datagen.store import Workspace
from datagen.synth import generate_scenes

BOX_KEYS = ("bbox2D_proj", "bbox2D_tight", "bbox2D_trunc")


def downscale_scene_set(src: Path, dst: Path, f: int) -> None:
    """An Omni3D scene set (``omni3d.json``, ``images/``, ``depth/`` uint16 mm PNG) at 1 / ``f`` of its
    resolution: images by area averaging, depth by pixel-centre nearest neighbour, K and 2D boxes by the
    pixel-centre rule, masks nearest-neighbour resized and re-encoded. 3D boxes are unchanged."""
    doc = json.loads((src / "omni3d.json").read_text())
    (dst / "images").mkdir(parents=True, exist_ok=True)
    (dst / "depth").mkdir(parents=True, exist_ok=True)
    sizes = {}
    for im in doc["images"]:
        w, h = im["width"] // f, im["height"] // f
        s = (w / im["width"], h / im["height"])
        sizes[im["id"]] = (im["width"], im["height"], w, h)
        rgb = cv2.imread(str(src / im["file_path"]), cv2.IMREAD_COLOR)
        cv2.imwrite(str(dst / im["file_path"]), cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA))
        stem = Path(im["file_path"]).stem
        depth = cv2.imread(str(src / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(dst / "depth" / f"{stem}.png"), resize_nearest(depth, (w, h)))
        im["K"] = scale_intrinsics(np.asarray(im["K"]), *s).tolist()
        im["width"], im["height"] = w, h
    for a in doc["annotations"]:
        W, H, w, h = sizes[a["image_id"]]
        for k in BOX_KEYS:
            if a.get(k) is not None:
                a[k] = scale_boxes_xyxy(np.asarray(a[k], dtype=np.float64), w / W, h / H).tolist()
        if a.get("segmentation"):
            rle = segmentation_to_rle(a["segmentation"], H, W)
            m = resize_nearest(decode_mask(rle, H, W).astype(bool), (w, h))
            enc = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
            a["segmentation"] = {"size": [h, w], "counts": enc["counts"].decode()}
            a["segmentation_pts"] = int(m.sum())
    (dst / "omni3d.json").write_text(json.dumps(doc))


def ready(name: str, settings: dict) -> tuple[bool, str]:
    if name == NONE:
        return True, ""
    cls = get_backend("superres", name)
    st = cls.status(cls.config_model(**settings.get(name, {})))
    return st.state is BackendState.ready, f"{st.state.value}: {st.detail}"


def speed(names: list[str], settings: dict, size: tuple[int, int], factor: int, repeat: int, image: Path) -> None:
    rgb = cv2.cvtColor(cv2.imread(str(image), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    out = (size[0] * factor, size[1] * factor)
    mp_in, mp_out = size[0] * size[1] / 1e6, out[0] * out[1] / 1e6
    print(f"\nspeed: {size[0]}x{size[1]} -> {out[0]}x{out[1]} (x{factor}), median of {repeat}")
    print(f"{'backend':<12} {'device':<10} {'s/image':>9} {'s/MP out':>10} {'s/MP in':>10}")
    for name in names:
        if name == NONE:
            continue
        ok, why = ready(name, settings)
        if not ok:
            print(f"{name:<12} not ready ({why})")
            continue
        cls = get_backend("superres", name)
        b = cls(cls.config_model(**settings.get(name, {})))
        b.setup(Config.from_dict({"superres": {"factor": factor}}))
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            b.upscale([small], [out])
            times.append(time.perf_counter() - t0)
        t = float(np.median(times))
        print(f"{name:<12} {getattr(b, 'device', 'cpu'):<10} {t:>9.3f} {t / mp_out:>10.3f} {t / mp_in:>10.2f}")


def refined_ransac(ws: Workspace) -> dict[str, tuple[list, list, list]]:
    rows = ws.query("SELECT annotation_id, center_cam, dimensions, R_cam FROM final_candidates "
                    "WHERE generator = 'ransac_pca'").to_pylist()
    return {r["annotation_id"]: (r["center_cam"], r["dimensions"], r["R_cam"]) for r in rows}


def gt_boxes(ws: Workspace) -> dict[str, tuple[list, list, list]]:
    out = {}
    for a in ws.read("annotations").to_pylist():
        g = a.get("gt_box3d")
        if g:
            out[a["annotation_id"]] = (g["center_cam"], g["dimensions"], g["R_cam"])
    return out


def ious(a: dict, b: dict, ids: list[str]) -> np.ndarray:
    def arr(d, i):
        return np.array([d[k][i] for k in ids], dtype=np.float64)

    return iou_3d(arr(a, 0), arr(a, 1), arr(a, 2), arr(b, 0), arr(b, 1), arr(b, 2))


def build(root: Path, scenes: Path, sets: list[str]) -> tuple[Workspace, float]:
    ws = Workspace.init(root, sets)
    ingest_omni3d(ws, scenes / "omni3d.json", scenes, depth_dir=scenes / "depth")
    t0 = time.perf_counter()
    rep = run_stages(ws, until_closure("rotate"), workers=1)
    if not rep.ok:
        raise SystemExit(f"{root}: {[f for s in rep.stages for f in s.failures]}")
    return ws, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--factor", type=int, default=4)
    ap.add_argument("--backends", default="none,lanczos,realesrgan,invsr")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--speed-size", default="160x120")
    ap.add_argument("--realesrgan-device", default="cpu")
    ap.add_argument("--skip-lifting", action="store_true", help="speed only")
    ap.add_argument("--keep", type=Path, default=None, help="build the workspaces here (default: a temp dir)")
    args = ap.parse_args()
    names = [n.strip() for n in args.backends.split(",") if n.strip()]
    unknown = [n for n in names if n != NONE and n not in backends("superres")]
    if unknown:
        raise SystemExit(f"unknown superres backends: {unknown}; known: {sorted(backends('superres'))}")
    settings = {"realesrgan": {"device": args.realesrgan_device}}
    size = tuple(int(x) for x in args.speed_size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="bench_superres_")) if args.keep is None else args.keep
    try:
        full = tmp / "scenes_full"
        if not (full / "omni3d.json").exists():
            generate_scenes(full, args.scenes, args.seed, preset="eval")
        speed(names, settings, size, args.factor, args.repeat, sorted((full / "images").iterdir())[0])
        if args.skip_lifting:
            return
        low = tmp / f"scenes_div{args.factor}"
        if not (low / "omni3d.json").exists():
            downscale_scene_set(full, low, args.factor)
        ws_full, t_full = build(tmp / "ws_full", full, [])
        ref, gt = refined_ransac(ws_full), gt_boxes(ws_full)
        runs: list[tuple[str, dict, float]] = [("full resolution", ref, t_full)]
        skipped: list[str] = []
        for name in names:
            label = f"1/{args.factor} + {name}"
            ok, why = ready(name, settings)
            if not ok:
                skipped.append(f"{label:<22} not ready ({why})")
                continue
            sets = [f"superres.backend={name}", f"superres.factor={args.factor}", "superres.max_long_edge=0"]
            sets += [f"superres.{name}.{k}={json.dumps(v)}" for k, v in settings.get(name, {}).items()]
            ws, t = build(tmp / f"ws_{name}", low, sets)
            runs.append((label, refined_ransac(ws), t))
        # "all": the annotations every run has a box for, so the medians compare the same objects.
        shared = sorted(set(gt).intersection(*(set(r) for _, r, _ in runs)))
        print(f"\nlifting: {args.scenes} eval scenes (seed {args.seed}) at 640x480 vs downscaled 1/{args.factor} "
              f"and brought back; refined ransac_pca (final_candidates), median 3D IoU; 'own': the annotations "
              f"this run and the full run have, 'all': the {len(shared)} every run has")
        print(f"{'run':<22} {'boxes':>6} {'vs full own':>12} {'vs full all':>12} {'vs GT own':>10} "
              f"{'vs GT all':>10} {'stages s':>9}")
        for label, got, t in runs:
            own = sorted(set(got) & set(ref) & set(gt))

            def med(a, b, ids):
                return float(np.median(ious(a, b, ids))) if ids else float("nan")

            print(f"{label:<22} {len(got):>6} {med(got, ref, own):>12.3f} {med(got, ref, shared):>12.3f} "
                  f"{med(got, gt, own):>10.3f} {med(got, gt, shared):>10.3f} {t:>9.1f}")
        for line in skipped:
            print(line)
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
