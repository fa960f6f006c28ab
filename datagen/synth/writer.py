"""Write a synthetic data set: RGB and depth PNGs, ``coco.json``, ``omni3d.json`` and a summary.

Layout under ``out_dir``::

    images/<stem>.png      RGB, uint8
    depth/<stem>.png       depth, uint16 millimetres, 0 = no measurement
    coco.json              COCO instances (bbox = visible-mask box, RLE segmentation)
    omni3d.json            Omni3D format plus ``gravity_cam`` per image and ``segmentation``
    synth_summary.json     the settings and measured statistics (what generate_scenes returns,
                           less the timings)

Image ids run 1..n (stem = zero-padded id) and annotation ids 1..m, identical in both JSON files.
Same seed -> same bytes on the same machine: scene i draws from its own child generator of
``SeedSequence(seed)``, JSON floats are rounded and keys sorted.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from pycocotools import mask as mask_utils

from datagen.synth.annotate import ObjectTruth, annotate
from datagen.synth.furniture import INDOOR_CATEGORIES
from datagen.synth.noise import dense_depth_noise, lidar_sparse_depth, spinning_lidar_depth, spinning_lidar_rays
from datagen.synth.presets import SynthPreset, get_preset
from datagen.synth.render import RenderOutput, render
from datagen.synth.rooms import sample_room_scene
from datagen.synth.scene import Scene, sample_scene
from datagen.synth.shapes import CATEGORIES, CategorySpec
from datagen.synth.street import STREET_CATEGORIES, sample_street_scene

FLOAT_DECIMALS = 6
DATASET_ID = 1
# How strongly the running shares of truncated / occluded objects pull the placement-mode
# probabilities towards a preset's targets (probability change per unit of share error).
STEER_GAIN = 1.5


def _rounded(x: Any) -> Any:
    """JSON-able copy with floats rounded (numpy scalars and arrays become Python values)."""
    if isinstance(x, dict):
        return {str(k): _rounded(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_rounded(v) for v in x]
    if isinstance(x, np.ndarray):
        return _rounded(x.tolist())
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        v = float(x)
        if not np.isfinite(v):
            return str(v)
        r = round(v, FLOAT_DECIMALS)
        return 0.0 if r == 0 else r  # no "-0.0"
    return x


def _dump(path: Path, obj: Any) -> None:
    """Write JSON atomically (temp file, then rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_rounded(obj), sort_keys=True, separators=(",", ":")))
    tmp.replace(path)


def _save_png(path: Path, arr: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp")
    # Level 1: noisy images barely compress better at higher levels, and encode 3-4x slower.
    Image.fromarray(arr).save(tmp, format="PNG", compress_level=1)
    tmp.replace(path)


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) m (0 = none) -> (H, W) uint16 mm; valid depths map to >= 1 so they stay valid. Depths
    beyond 65.535 m, which uint16 millimetres cannot hold, become 0 (no measurement), not a false
    65.535 m (the lidar preset's far returns; a real millimetre frame loses them the same way)."""
    mm = np.round(depth_m.astype(np.float64) * 1000.0)
    mm = np.where((depth_m > 0) & (mm <= 65535), np.clip(mm, 1, 65535), 0)
    return mm.astype(np.uint16)


def rle(mask: np.ndarray) -> dict:
    """COCO compressed RLE of a (H, W) bool mask, counts as str."""
    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(r["size"][0]), int(r["size"][1])], "counts": r["counts"].decode("ascii")}


def _settings(p: SynthPreset, sparse_depth: bool, depth_noise: bool) -> dict:
    if sparse_depth and p.spinning_lidar is not None:
        model = {"kind": "lidar_spinning", **dataclasses.asdict(p.spinning_lidar),
                 "n_beams": len(p.spinning_lidar.elevations_deg())}
    elif sparse_depth:
        model = {"kind": "lidar_sparse", **dataclasses.asdict(p.lidar)}
    elif depth_noise:
        model = {"kind": "kinect_dense", **dataclasses.asdict(p.depth_noise)}
    else:
        model = {"kind": "clean"}
    sizes = (
        "uniform in real-world ranges per category"
        if p.size_factor is None
        else f"nominal size x log-uniform factor in [{p.size_factor[0]}, {p.size_factor[1]}], per axis"
    )
    return {"depth_model": model, "size_model": sizes}


def render_with_sensor(
    scene: Scene, p: SynthPreset, sparse_depth: bool, depth_noise: bool, render_rng: np.random.Generator,
    noise_rng: np.random.Generator,
) -> tuple[RenderOutput, np.ndarray]:
    """Render ``scene`` and measure its depth with the preset's sensor: the spinning LiDAR (sparse
    depth and ``p.spinning_lidar`` set), the row pattern (sparse depth), the Kinect-like model
    (``depth_noise``) or none. Returns (the render, depth (H, W) float32 m, 0 = no measurement)."""
    cam = scene.camera
    lidar_rays = dirs_cam = None
    if sparse_depth and p.spinning_lidar is not None:
        dirs_cam = spinning_lidar_rays(cam.K, cam.width, cam.height, noise_rng, p.spinning_lidar)
        origin_w = cam.C_w + cam.R_wc @ np.asarray(p.spinning_lidar.origin_cam_m)
        lidar_rays = np.concatenate([np.broadcast_to(origin_w, dirs_cam.shape), dirs_cam @ cam.R_wc.T], 1)
    rendered = render(scene, render_rng, p.rgb_noise_std, lidar_rays=lidar_rays)
    if dirs_cam is not None:
        depth = spinning_lidar_depth(rendered.lidar, dirs_cam, cam.K, cam.width, cam.height, noise_rng,
                                     p.spinning_lidar)
    elif sparse_depth:
        depth = lidar_sparse_depth(rendered.depth_m, noise_rng, p.lidar)
    elif depth_noise:
        depth = dense_depth_noise(rendered.depth_m, rendered.cos_incidence, noise_rng, p.depth_noise,
                                  albedo=rendered.albedo_px, specular=rendered.specular, fx=float(cam.K[0, 0]))
    else:
        depth = rendered.depth_m
    return rendered, depth


def write_dataset(
    out_dir: Path,
    n_scenes: int,
    seed: int,
    sparse_depth: bool = False,
    preset: str | SynthPreset | None = None,
    width: int | None = None,
    height: int | None = None,
    depth_noise: bool = True,
) -> dict:
    """Render and write ``n_scenes`` scenes; see :func:`datagen.synth.generate_scenes`.

    ``depth_noise`` False writes the clean raycast depth (for tests that need exact geometry);
    it is ignored with sparse depth. ``width`` / ``height`` None: the preset's resolution.
    """
    t0 = time.perf_counter()
    p = get_preset(preset, sparse_depth)
    sparse_depth = sparse_depth or p.sparse_depth
    width = p.width if width is None else width
    height = p.height if height is None else height
    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    (out_dir / "depth").mkdir(parents=True, exist_ok=True)
    specs_used: tuple[CategorySpec, ...] = {"street": STREET_CATEGORIES, "room": INDOOR_CATEGORIES}.get(
        p.scene, CATEGORIES)
    # One category per annotated name: several specs may draw variants of one (floor / table lamp).
    categories_used: list[CategorySpec] = []
    for c in specs_used:
        if all(u.category != c.category for u in categories_used):
            categories_used.append(c)
    cat_id = {c.category: k + 1 for k, c in enumerate(categories_used)}
    coco_images, coco_anns, o3_images, o3_anns = [], [], [], []
    n_occ = n_trunc = n_ann = n_dropped = n_placed = n_tried = n_clutter = 0
    per_cat = {c.category: 0 for c in categories_used}
    per_scene: list[int] = []
    valid_share: list[float] = []
    distances: list[float] = []
    returns: list[int] = []
    p_edge, p_behind = p.p_edge, p.p_behind
    for i in range(n_scenes):
        image_id = i + 1
        scene_ss, render_ss, noise_ss = np.random.SeedSequence(seed, spawn_key=(i,)).spawn(3)
        if p.scene == "street":
            scene = sample_street_scene(np.random.default_rng(scene_ss), p, width, height)
        elif p.scene == "room":
            scene = sample_room_scene(np.random.default_rng(scene_ss), p, width, height, p_edge, p_behind)
        else:
            scene = sample_scene(np.random.default_rng(scene_ss), p, width, height, p_edge, p_behind)
        rendered, depth = render_with_sensor(scene, p, sparse_depth, depth_noise, np.random.default_rng(render_ss),
                                             np.random.default_rng(noise_ss))
        depth_mm = depth_to_mm(depth)
        # Annotations count what the written file holds, i.e. depths after millimetre rounding.
        truths, dropped = annotate(scene, rendered, depth_mm.astype(np.float32) / 1000.0, p.min_visible_px)
        valid_share.append(float(np.mean(depth_mm > 0)))
        distances += [float(t.center_cam[2]) for t in truths]
        returns += [t.lidar_pts for t in truths]
        stem = f"{image_id:06d}"
        _save_png(out_dir / "images" / f"{stem}.png", rendered.rgb)
        _save_png(out_dir / "depth" / f"{stem}.png", depth_mm)
        rel = f"images/{stem}.png"
        coco_images.append({"id": image_id, "file_name": rel, "width": width, "height": height})
        o3_images.append({
            "id": image_id, "dataset_id": DATASET_ID, "file_path": rel, "width": width, "height": height,
            "K": scene.camera.K, "src_90_rotate": 0, "src_flagged": False,
            "gravity_cam": scene.camera.gravity_cam,
        })
        for t in truths:
            n_ann += 1
            coco_anns.append(_coco_ann(n_ann, image_id, cat_id[t.category], t))
            o3_anns.append(_omni3d_ann(n_ann, image_id, cat_id[t.category], t))
            per_cat[t.category] += 1
            n_occ += t.visibility < p.occluded_below_visibility
            n_trunc += t.truncation > p.truncated_above
        per_scene.append(len(truths))
        n_dropped += dropped
        n_placed += sum(o.annotated for o in scene.objects)
        n_clutter += sum(not o.annotated for o in scene.objects)
        n_tried += scene.attempted
        # Steering: the running shares pull the placement modes towards the targets, so long runs
        # converge on them whatever the resolution or camera draws do to individual scenes.
        if n_ann:
            if p.target_share_truncated is not None:
                p_edge = float(np.clip(p.p_edge + STEER_GAIN * (p.target_share_truncated - n_trunc / n_ann),
                                       0.02, 0.9))
            if p.target_share_occluded is not None:
                p_behind = float(np.clip(p.p_behind + STEER_GAIN * (p.target_share_occluded - n_occ / n_ann),
                                         0.02, 0.9))
    categories = [
        {"id": cat_id[c.category], "name": c.category, "supercategory": c.supercategory} for c in categories_used
    ]
    _dump(out_dir / "coco.json", {
        "info": {"description": f"datagen synthetic scenes, preset {p.name}, seed {seed}"},
        "images": coco_images, "annotations": coco_anns, "categories": categories,
    })
    summary = {
        "generator": "datagen.synth",
        "preset": p.name,
        "seed": seed,
        "n_scenes": n_scenes,
        "width": width,
        "height": height,
        "sparse_depth": sparse_depth,
        **_settings(p, sparse_depth, depth_noise),
        "depth_png": "uint16, millimetres (depth_m = value * 0.001), 0 = no measurement",
        "objects_per_scene": {
            **_tried(p),
            "placed_mean": n_placed / max(n_scenes, 1),
            "annotated_mean": n_ann / max(n_scenes, 1),
            "annotated_min": min(per_scene, default=0),
            "annotated_max": max(per_scene, default=0),
        },
        "depth_valid_share": _spread(valid_share),
        "object_depth_m": _spread(distances),
        "object_valid_depth_px": {**_spread(returns), "share_ge_30": float(np.mean(np.array(returns) >= 30))
                                 if returns else 0.0},
        "share_occluded": n_occ / max(n_ann, 1),
        "share_truncated": n_trunc / max(n_ann, 1),
        "occluded_definition": f"visibility < {p.occluded_below_visibility}",
        "truncated_definition": f"truncation > {p.truncated_above}",
        "target_share_occluded": p.target_share_occluded,
        "target_share_truncated": p.target_share_truncated,
        "final_p_edge": p_edge,
        "final_p_behind": p_behind,
        "counts": {
            "images": n_scenes,
            "annotations": n_ann,
            "objects_tried": n_tried,
            "objects_placed": n_placed,
            "objects_dropped_not_visible": n_dropped,
            "clutter_placed": n_clutter,
            "per_category": per_cat,
        },
        "categories": [c.category for c in categories_used],
        "preset_settings": p.to_dict(),
    }
    _dump(out_dir / "omni3d.json", {
        "info": {
            "id": DATASET_ID, "source": "datagen.synth", "name": f"synth-{p.name}", "split": "synth",
            "version": "1", "url": "", "seed": seed, "preset": p.name,
        },
        "images": o3_images, "annotations": o3_anns,
        "categories": [{"id": c["id"], "name": c["name"]} for c in categories],
    })
    _dump(out_dir / "synth_summary.json", summary)
    seconds = time.perf_counter() - t0
    return {**_rounded(summary), "seconds": round(seconds, 3),
            "seconds_per_scene": round(seconds / max(n_scenes, 1), 4)}


def _tried(p: SynthPreset) -> dict:
    """What the layout tries to place per scene: the indoor floor / stacked ranges, or the street's
    road users (count ranges, van and truck probabilities)."""
    if p.scene == "street" and p.street is not None:
        keys = ("n_car", "n_pedestrian", "n_cyclist", "p_van", "p_truck")
        return {"tried": {k: getattr(p.street, k) for k in keys}}
    return {"floor_tried": list(p.n_floor), "stacked_tried": list(p.n_stacked)}


def _spread(x: list[float] | list[int]) -> dict:
    """mean, min, 10/50/90 % quantiles and max of a list (zeros when empty)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return {"mean": 0.0, "min": 0.0, "p10": 0.0, "median": 0.0, "p90": 0.0, "max": 0.0}
    q = np.quantile(a, [0.1, 0.5, 0.9])
    return {"mean": float(a.mean()), "min": float(a.min()), "p10": float(q[0]), "median": float(q[1]),
            "p90": float(q[2]), "max": float(a.max())}


def _coco_ann(ann_id: int, image_id: int, category_id: int, t: ObjectTruth) -> dict:
    # COCO boxes use pixel-corner coordinates (pixel i spans [i, i + 1)); ours put pixel centres at
    # integers, so the COCO box is ours shifted by +0.5 (ingest shifts it back).
    x0, y0, x1, y1 = (v + 0.5 for v in t.bbox2D_tight)
    return {
        "id": ann_id, "image_id": image_id, "category_id": category_id,
        "bbox": [x0, y0, x1 - x0, y1 - y0], "area": t.segmentation_pts, "iscrowd": 0,
        "segmentation": rle(t.mask),
    }


def _omni3d_ann(ann_id: int, image_id: int, category_id: int, t: ObjectTruth) -> dict:
    return {
        "id": ann_id, "image_id": image_id, "category_id": category_id, "category_name": t.category,
        "valid3D": True, "behind_camera": False,
        "bbox2D_tight": t.bbox2D_tight, "bbox2D_proj": t.bbox2D_proj, "bbox2D_trunc": t.bbox2D_trunc,
        "bbox3D_cam": t.corners_cam, "center_cam": t.center_cam, "dimensions": t.dimensions,
        "R_cam": t.R_cam, "visibility": t.visibility, "truncation": t.truncation,
        "segmentation_pts": t.segmentation_pts, "lidar_pts": t.lidar_pts, "depth_error": -1,
        "segmentation": rle(t.mask),
    }
