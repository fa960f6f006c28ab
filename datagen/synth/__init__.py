"""Synthetic RGB-D scenes with exact 3D ground truth, rendered by Open3D raycasting: indoor rooms
(presets ``default`` and ``eval``), furnished rooms with real-shaped furniture (``indoor``) and
KITTI-like streets seen by a spinning LiDAR (``lidar``).

Each indoor scene is a room (floor, ceiling, two or three walls) with objects of 12 categories (box,
cabinet, bed, table, chair, sofa, shelf, lamp, trash can, bottle, cup, monitor) built from
cuboids and cones, standing on the floor at random yaw or on tables / cabinets / shelf boards,
seen by a random pinhole camera (height 1.0-1.8 m, pitch 5-30° down, roll ±5°, fx = fy in
[0.8, 1.2] x width). The GT box of an object is the bounding box of its mesh in its own upright
frame, in the camera frame of ARCHITECTURE.md. See :mod:`datagen.synth.writer` for the files.

Usage::

    from datagen.synth import generate_scenes
    summary = generate_scenes(Path("out"), n_scenes=20, seed=0)            # default preset
    summary = generate_scenes(Path("bench"), n_scenes=200, seed=0, preset="eval")
    summary = generate_scenes(Path("kitti"), n_scenes=16, seed=7, preset="lidar")   # 1242 x 375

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

Indoor preset (``INDOOR_PRESET``, ``preset="indoor"``; :mod:`datagen.synth.rooms`,
:mod:`datagen.synth.furniture`), real-shaped rooms as handheld RGB-D captures see them (issue 21):

- Furniture built from parts: beds (frame on legs or a divan, mattress, duvet, pillows, a 0.9-1.6
  m headboard, a footboard on half), dressers (a chest of drawers 0.72-1.0 m high, on three of four
  a framed specular mirror standing on its back edge, up to 2.1 m), night stands, floor lamps (a
  shade on a 1-1.5 cm pole) and table lamps (on night stands, dressers, tables, desks), chairs on
  legs (a third with arms, a fifth office chairs on a five-star base), dining and coffee tables on
  legs (labelled ``table``), desks, sofas (back, arms, cushions, feet), monitors on a stand
  (specular screen), bookcases, ottomans. Clutter never annotated: rugs, pictures, plants, floor
  boxes, books and mugs on tables. Sizes uniform in the real ranges of
  :data:`datagen.synth.furniture.INDOOR_CATEGORIES`.
- Rooms: bedroom (p 0.45), living room (0.25), study (0.2), dining room (0.1), each drawing its
  pieces (:data:`datagen.synth.rooms.ROOM_TYPES`); beds, dressers, bookcases, desks and sofas mostly
  against a wall, night stands beside a bed's head, chairs at a table's sides. No annotated floor
  piece is cut by the view by more than half of its projected box (stacked lamps and monitors are
  not checked).
- Camera: handheld, 1.0-1.7 m high, roll within ±15°, pitch -5..15° (down positive), yaw ±25°,
  fx = fy = 0.78-0.92 x width (a Kinect's ~58° horizontal field of view).
- Depth (structured light, Kinect v1-like): sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m; range
  0.5-8 m; holes where the projector, 7.5 cm left of the camera, is shadowed by a nearer surface;
  40 % of depth-edge pixels dropped (20 % of the rest flying); dark surfaces (albedo < 0.12) drop
  out with probability up to 0.7, specular ones (mirrors, screens) 0.9; beyond 6 m the dropout
  grows to 0.4 at 8 m; plus the default preset's random holes and grazing dropout.
- GT boxes: gravity-aligned, around the whole mesh (headboard, mirror, shade and base included).
- Measured (``synth --preset indoor --scenes 30``, seeds 7 / 11 / 5): annotated objects per image
  4.0 / 3.9 / 3.9 (1-8), clutter pieces 3.9 / 4.3 / 3.8; 38 / 31 / 42 % occluded (visibility <
  0.9), 51 / 42 / 46 % truncated (> 0.05; 16-20 % beyond 0.33: large pieces near a handheld
  camera; the 25 % target is not reached); object depth median 3.3 / 3.3 / 3.1 m (10 % below
  2.1-2.3 m, 10 % beyond 4.0-4.4 m, 1.1-5.9 m); valid depth pixels 94-95 % per set (83-99 % per
  frame).

Lidar preset (``LIDAR_PRESET``, ``preset="lidar"``; also ``sparse_depth=True`` with no preset), a
KITTI-like driving frame (:mod:`datagen.synth.street`):

- Camera: 1242 x 375 px, fx = fy = 0.56-0.60 x width (695-745 px; KITTI ~720), principal point at
  (0.49 W, 0.46 H) +- 1 %, 1.55-1.75 m above the road, pitch -1..1.5° (down), roll +-1°, yaw +-3°
  from the road's direction.
- Street: 2-4 lanes of 3.5 m with the camera in a right-hand lane, parking strips (p 0.6 per side,
  2.3 m), sidewalks 2-4.5 m, building blocks (4-18 m high, 8-35 m long, 10 % gaps) set back 0-6 m,
  a cross street's block 45-100 m ahead (p 0.5), 3-10 poles and trees on the sidewalks (not
  annotated). Sunlight, asphalt and dashed lane lines in the RGB.
- Objects: 1-7 cars, a van (p 0.35), a truck (p 0.15), 0-1 cyclists, 0-3 pedestrians, sizes uniform
  in real-world ranges (car L 3.5-4.9, W 1.55-1.9, H 1.38-1.7 m; van 4.4-5.6 x 1.8-2.05 x 1.85-2.5;
  truck 6-11 x 2.3-2.55 x 2.8-3.7; pedestrian 0.45-1.0 x 0.45-0.75 x 1.5-1.95; cyclist 1.5-1.9 x
  0.5-0.8 x 1.5-1.9). Vehicles 5-70 m ahead in the lanes (oncoming in the left half) or parked
  (p 0.4), 8 % at any yaw; pedestrians and cyclists 5-45 m ahead, on sidewalks or crossing (p 0.25),
  cyclists at their lane's edge. Glass cabins; dark paints, tyres and clothes.
- Depth: a spinning 64-beam LiDAR (:class:`datagen.synth.presets.SpinningLidar`), beams at fixed
  elevations +2° .. -8.33° in 1/3° steps and -8.83° .. -24.33° in 1/2° steps (0.42° apart on
  average), 0.17° azimuth steps (10 Hz), 8 cm above and 27 cm behind the camera; range noise 2 cm;
  a return needs albedo x |cos incidence|^0.5 >= 0.015 (range / 50 m)^2 (x a log-normal jitter of
  0.3), so dark, grazing and far surfaces drop out; glass returns 15 % of its beams; 1 % random
  dropouts; max range 120 m. Returns are projected into the image (nearest pixel, nearest depth
  wins) and written as uint16 millimetres like KITTI's projected velodyne frames; a millimetre
  PNG holds at most 65.535 m, so returns beyond that are not written.
- Measured (``synth --preset lidar --scenes 16``, seeds 7 / 11 / 5): valid pixels 4.2 / 4.0 /
  4.1 % on average (3.6-4.5 % per frame; KITTI ~4 %); annotated objects per frame 4.8 / 6.3 / 5.5
  (1-10), 21-31 % occluded, 5-7 % truncated; object depth median 32 / 31 / 30 m (10 % below
  9-12 m, 10 % beyond 57-60 m, 5.6-69 m); 73-81 % of the objects have >= 30 returns on them
  (median 68-88, 10 % with <= 17). ``synth_summary.json`` reports these statistics
  (``depth_valid_share``, ``object_depth_m``, ``object_valid_depth_px``) for every set.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from datagen.synth.presets import (
    DEFAULT_PRESET,
    EVAL_PRESET,
    INDOOR_PRESET,
    LIDAR_PRESET,
    PRESETS,
    DepthNoise,
    LidarNoise,
    SpinningLidar,
    StreetLayout,
    SynthPreset,
    get_preset,
)
from datagen.synth.writer import write_dataset

__all__ = [
    "DEFAULT_PRESET",
    "EVAL_PRESET",
    "INDOOR_PRESET",
    "LIDAR_PRESET",
    "PRESETS",
    "DepthNoise",
    "LidarNoise",
    "SpinningLidar",
    "StreetLayout",
    "SynthPreset",
    "generate_scenes",
]


TILT_FLOOR_VIEW_M = 4.0  # the shallowest room is 4.5 m deep (scene.sample_scene)


def generate_scenes(
    out_dir: Path,
    n_scenes: int,
    seed: int,
    sparse_depth: bool = False,
    preset: str | None = None,
    width: int | None = None,
    height: int | None = None,
    camera_tilt_deg: float | None = None,
) -> dict:
    """Render ``n_scenes`` scenes at ``width`` x ``height`` px into ``out_dir`` and return a summary.

    ``preset``: None or "default", "eval", "indoor" or "lidar" (see the module docstring). ``sparse_depth``
    writes LiDAR-like sparse depth instead of dense sensor depth: with no preset that is the lidar
    preset; the indoor presets keep their row pattern. ``width`` / ``height`` None: the preset's
    resolution (640 x 480; lidar 1242 x 375). The summary (JSON-able) holds the
    depth noise model, objects per scene, measured shares of occluded and truncated objects,
    counts of images / annotations / categories and the full preset, plus wall-clock
    ``seconds`` and ``seconds_per_scene`` (the copy written to synth_summary.json has no timings).
    Same seed -> same bytes of every file on the same machine.

    ``camera_tilt_deg`` D: cameras with roll and pitch drawn uniformly in [-D, D] degrees about level
    (instead of the preset's pitch range and roll), e.g. to measure gravity estimators; the GT K,
    gravity and depth stay exact. A pose whose bottom row meets the floor farther than
    TILT_FLOOR_VIEW_M (or not at all: tilted up at walls and ceiling, where no object can stand) is
    drawn again, since every image of a detection dataset shows objects. The preset in the summary
    records the ranges used.
    """
    if camera_tilt_deg is not None:
        if not 0.0 <= camera_tilt_deg < 90.0:
            raise ValueError(f"camera_tilt_deg must be in [0, 90), got {camera_tilt_deg}")
        base = get_preset(preset if preset is not None or not sparse_depth else "lidar")
        preset = dataclasses.replace(base, pitch_deg=(-float(camera_tilt_deg), float(camera_tilt_deg)),
                                     roll_deg=float(camera_tilt_deg), floor_view_max_m=TILT_FLOOR_VIEW_M)
    return write_dataset(Path(out_dir), n_scenes, seed, sparse_depth=sparse_depth, preset=preset,
                         width=width, height=height)
