"""How many composite-filter calls the CPU seam pre-check saves, and how often it disagrees with the labels.

Synthetic collages are built from ``datagen synth`` renders (label composite): two images side by
side, two stacked, a 2x2 grid, a side-by-side pair with a 6 px white gutter, and a picture-in-picture
inset (a quarter-size image pasted into a corner of another). The single renders themselves are
the negatives (label single), for every preset given. Each image is downscaled to
``composite.max_side`` like the stage does, then :func:`datagen.vlm.seams.precheck` answers
composite / single / ask at the configured thresholds; the script prints, per kind, how many were
answered without a call and how many of those answers are wrong, and the seam-strength quantiles.

    .venv/bin/python benchmarks/bench_composite_seams.py --scenes 12 --seed 3   # the figures in docs/vlm.md
    .venv/bin/python benchmarks/bench_composite_seams.py --composite-min 0.75  # a lower "composite" threshold
    .venv/bin/python benchmarks/bench_composite_seams.py --single-max 0.3   # also answer clear singles
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's datagen

from datagen.synth import generate_scenes  # noqa: E402
from datagen.vlm.config import CompositeConfig  # noqa: E402
from datagen.vlm.crops import whole_image  # noqa: E402
from datagen.vlm.seams import precheck  # noqa: E402


def _resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    return np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR))


def collages(images: list[np.ndarray], rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    out = []
    n = len(images)
    for k in range(n):
        a, b, c, d = (images[(k + j) % n] for j in (0, 1, 2, 3))
        h, w = a.shape[:2]
        out.append(("side_by_side", np.concatenate([_resize(a, w // 2, h), _resize(b, w - w // 2, h)], axis=1)))
        out.append(("stacked", np.concatenate([_resize(a, w, h // 2), _resize(b, w, h - h // 2)], axis=0)))
        top = np.concatenate([_resize(a, w // 2, h // 2), _resize(b, w - w // 2, h // 2)], axis=1)
        bottom = np.concatenate([_resize(c, w // 2, h - h // 2), _resize(d, w - w // 2, h - h // 2)], axis=1)
        out.append(("grid_2x2", np.concatenate([top, bottom], axis=0)))
        gw = 6
        gut = np.full((h, gw, 3), 255, np.uint8)
        half = (w - gw) // 2
        out.append(("gutter_pair", np.concatenate([_resize(a, half, h), gut, _resize(b, w - gw - half, h)], axis=1)))
        inset = a.copy()
        small = _resize(b, w // 4, h // 4)
        y, x = int(rng.integers(0, 2)) * (h - h // 4), int(rng.integers(0, 2)) * (w - w // 4)
        inset[y: y + h // 4, x: x + w // 4] = small
        out.append(("inset", inset))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--presets", default="default,eval,indoor")
    ap.add_argument("--composite-min", type=float, default=CompositeConfig().seam_composite_min)
    ap.add_argument("--single-max", type=float, default=CompositeConfig().seam_single_max)
    args = ap.parse_args()
    max_side = CompositeConfig().max_side
    rng = np.random.default_rng(args.seed)
    singles: list[np.ndarray] = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets.split(","):
            d = Path(tmp) / preset
            generate_scenes(d, args.scenes, args.seed, preset=preset)
            for p in sorted((d / "images").glob("*.png")):
                singles.append(np.asarray(Image.open(p).convert("RGB")))
    cases = [("single", im) for im in singles] + collages(singles, rng)
    stats: dict[str, dict[str, int]] = {}
    strengths: dict[str, list[float]] = {}
    for kind, img in cases:
        verdict, seam = precheck(whole_image(img, max_side), args.composite_min, args.single_max)
        label = kind != "single"
        s = stats.setdefault(kind, {"n": 0, "answered": 0, "wrong": 0})
        s["n"] += 1
        strengths.setdefault(kind, []).append(seam.strength)
        if verdict is not None:
            s["answered"] += 1
            s["wrong"] += int(verdict != label)
    print(f"seam pre-check: composite if strength >= {args.composite_min}, single if < {args.single_max}; "
          f"{len(singles)} synth renders ({args.presets}), {args.scenes} scenes x seed {args.seed}")
    print(f"{'kind':14s} {'n':>5s} {'no call':>8s} {'wrong':>6s}   strength q10 / q50 / q90")
    tot = {"n": 0, "answered": 0, "wrong": 0}
    for kind, s in stats.items():
        q = np.quantile(strengths[kind], [0.1, 0.5, 0.9])
        print(f"{kind:14s} {s['n']:5d} {s['answered']:8d} {s['wrong']:6d}   {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}")
        for k in tot:
            tot[k] += s[k]
    print(f"{'all':14s} {tot['n']:5d} {tot['answered']:8d} {tot['wrong']:6d}   "
          f"calls saved {tot['answered'] / tot['n']:.1%}, disagreements {tot['wrong']} "
          f"({tot['wrong'] / max(tot['answered'], 1):.1%} of the answers)")


if __name__ == "__main__":
    main()
