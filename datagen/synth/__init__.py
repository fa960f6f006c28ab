"""Synthetic indoor RGB-D scenes with exact 3D ground truth, rendered by Open3D raycasting.

Each scene is a room (floor, ceiling, two or three walls) with objects of 12 categories (box,
cabinet, bed, table, chair, sofa, shelf, lamp, trash can, bottle, cup, monitor) built from
cuboids and cones, standing on the floor at random yaw or on tables / cabinets / shelf boards,
seen by a random pinhole camera (height 1.0-1.8 m, pitch 5-30° down, roll ±5°, fx = fy in
[0.8, 1.2] x width). The GT box of an object is the bounding box of its mesh in its own upright
frame, in the camera frame of ARCHITECTURE.md. See :mod:`datagen.synth.writer` for the files.

Usage::

    from datagen.synth import generate_scenes
    summary = generate_scenes(Path("out"), n_scenes=20, seed=0)            # default preset
    summary = generate_scenes(Path("bench"), n_scenes=200, seed=0, preset="eval")

Eval preset (``EVAL_PRESET``, ``preset="eval"``), a pinned benchmark setting:

- Depth: Kinect-like, axial std sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m; 1 % random dropouts plus
  up to 40 % more at grazing incidence (linear from 70° to 90°); 1-5 round holes of radius
  0.5-2.5 % of the width; flying pixels (random fg/bg mix) with probability 0.5 at depth steps
  > 0.08 m; range 0.4-8 m. With ``sparse_depth=True``: LiDAR-like, 32-64 evenly spaced scan rows,
  every 2nd column, std 0.01 m + 0.001 z, 5 % dropouts, everything else 0.
- Objects per scene: 7 floor objects and 3 stacked small objects tried (the layout skips one that
  finds no free spot; the summary reports the placed and annotated means).
- Sizes: nominal category size (midpoints of the real-world ranges in
  :data:`datagen.synth.shapes.CATEGORIES`) x an independent log-uniform factor in [0.5, 2] per
  axis, i.e. deliberately wider than real-world size priors, so that a method cannot score by
  predicting the prior.
- Target shares: 30 % of annotated objects occluded (visibility < 0.9) and 20 % truncated
  (truncation > 0.05). Placement modes (edge of view / behind another object) are steered
  scene by scene towards these targets; the summary reports the measured shares.
- Camera and the drop rule (objects with < 50 visible pixels are not annotated) as the default.

The default preset draws 4-9 floor and 0-4 stacked objects, sizes uniform in the real-world
ranges, the same noise models, and has no share targets.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from datagen.synth.presets import (
    DEFAULT_PRESET,
    EVAL_PRESET,
    PRESETS,
    DepthNoise,
    LidarNoise,
    SynthPreset,
    get_preset,
)
from datagen.synth.writer import write_dataset

__all__ = [
    "DEFAULT_PRESET",
    "EVAL_PRESET",
    "PRESETS",
    "DepthNoise",
    "LidarNoise",
    "SynthPreset",
    "generate_scenes",
]


def generate_scenes(
    out_dir: Path,
    n_scenes: int,
    seed: int,
    sparse_depth: bool = False,
    preset: str | None = None,
    width: int = 640,
    height: int = 480,
    camera_tilt_deg: float | None = None,
) -> dict:
    """Render ``n_scenes`` scenes at ``width`` x ``height`` px into ``out_dir`` and return a summary.

    ``preset``: None or "default", or "eval" (see the module docstring). ``sparse_depth`` writes
    LiDAR-like sparse depth instead of dense sensor depth. The summary (JSON-able) holds the
    depth noise model, objects per scene, measured shares of occluded and truncated objects,
    counts of images / annotations / categories and the full preset, plus wall-clock
    ``seconds`` and ``seconds_per_scene`` (the copy written to synth_summary.json has no timings).
    Same seed -> same bytes of every file on the same machine.

    ``camera_tilt_deg`` D: cameras with roll and pitch drawn uniformly in [-D, D] degrees about level
    (instead of the preset's pitch range and roll), e.g. to measure gravity estimators; the GT K,
    gravity and depth stay exact. The preset in the summary records the ranges used.
    """
    p = get_preset(preset)
    if camera_tilt_deg is not None:
        if not 0.0 <= camera_tilt_deg < 90.0:
            raise ValueError(f"camera_tilt_deg must be in [0, 90), got {camera_tilt_deg}")
        p = dataclasses.replace(p, pitch_deg=(-float(camera_tilt_deg), float(camera_tilt_deg)),
                                roll_deg=float(camera_tilt_deg))
    return write_dataset(Path(out_dir), n_scenes, seed, sparse_depth=sparse_depth, preset=p,
                         width=width, height=height)
