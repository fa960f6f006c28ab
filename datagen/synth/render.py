"""Raycast a scene with Open3D: clean depth, per-pixel object ids, unoccluded coverage, shaded RGB.

One primary ray per pixel centre (pixel (col i, row j) at (i, j), ARCHITECTURE.md) from the camera
centre, with direction of camera-frame z = 1 so that the hit distance is the depth z in metres.
The unoccluded coverage of each object (pixels it would cover if nothing stood in front of it)
comes from the same rays' full intersection lists, so no per-object re-render is needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from datagen.synth.scene import Scene, projected_box

Rng = np.random.Generator
# Room surface albedos (RGB in [0, 1]) to draw from.
FLOOR_COLOURS = [(0.55, 0.40, 0.27), (0.72, 0.62, 0.48), (0.45, 0.45, 0.47), (0.80, 0.78, 0.74)]
WALL_COLOURS = [(0.88, 0.86, 0.82), (0.80, 0.84, 0.86), (0.86, 0.80, 0.70), (0.70, 0.74, 0.68)]
MISS_COLOUR = np.array([0.55, 0.6, 0.65], dtype=np.float32)
# What a pixel shows, for the texture rules.
KIND_FLOOR, KIND_WALL, KIND_OBJECT, KIND_MISS = 0, 1, 2, 3


@dataclass
class RenderOutput:
    """Per-pixel results of one render, all (H, W) unless noted.

    depth_m float32 clean depth z (m, 0 where no surface); obj_index int32 index into
    ``scene.objects`` of the visible object (-1 = room surface or nothing); cos_incidence float32
    |cos| of the angle between surface normal and ray (0 where no surface); rgb (H, W, 3) uint8;
    unoccluded_px (n_objects,) int64 pixels each object covers with every other object removed.
    lidar: the hits of the extra rays ``render`` was given (None without): ``range_m`` (n,) distance
    along the unit ray (inf = no hit), ``obj_index`` (n,) as above, ``albedo`` (n,) the surface's
    mean RGB albedo, ``glass`` (n,) bool, ``cos_incidence`` (n,). albedo_px (H, W) float32 the seen
    surface's mean RGB albedo (0 where no surface) and specular (H, W) bool (mirrors, screens), for
    the sensor models.
    """

    depth_m: np.ndarray
    obj_index: np.ndarray
    cos_incidence: np.ndarray
    rgb: np.ndarray
    unoccluded_px: np.ndarray
    lidar: dict[str, np.ndarray] | None = None
    albedo_px: np.ndarray | None = None
    specular: np.ndarray | None = None


def _value_noise(p: np.ndarray, freqs: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """Smooth pseudo-texture in [-1, 1] from world points p (N, 3) m: a sum of plane waves."""
    return np.sin(p @ freqs.T.astype(np.float32) + phases.astype(np.float32)).mean(axis=1)


def render(scene: Scene, rng: Rng, rgb_noise_std: float = 2.0, lidar_rays: np.ndarray | None = None) -> RenderOutput:
    """Raycast ``scene`` at its camera's resolution; ``rng`` draws textures, light and image noise
    (Gaussian, std ``rgb_noise_std`` in 8-bit levels). ``lidar_rays`` (n, 6) world origins and unit
    directions (m) are cast too, into ``RenderOutput.lidar``. The scene's room may be a
    :class:`datagen.synth.street.Street` (sunlight, asphalt and lane markings)."""
    from datagen.synth.street import Street

    cam = scene.camera
    W, H = cam.width, cam.height
    rc = o3d.t.geometry.RaycastingScene()
    street = scene.room if isinstance(scene.room, Street) else None
    albedos: list[np.ndarray] = []
    owner: list[int] = []  # geometry id -> object index (-1: room)
    kinds: list[int] = []
    if street is not None:
        for kind, v, t, col in street.surfaces():
            gid = rc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))
            assert gid == len(owner)
            albedos.append(np.broadcast_to(np.asarray(col, dtype=np.float32), (len(t), 3)))
            owner.append(-1)
            kinds.append(KIND_FLOOR if kind == "floor" else KIND_WALL)
    else:
        floor_col = np.array(FLOOR_COLOURS[int(rng.integers(len(FLOOR_COLOURS)))]) * rng.uniform(0.9, 1.1)
        wall_col = np.array(WALL_COLOURS[int(rng.integers(len(WALL_COLOURS)))]) * rng.uniform(0.92, 1.05)
        for name, v, t in scene.room.surfaces():
            gid = rc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))
            assert gid == len(owner)
            col = {"floor": floor_col, "ceiling": np.array([0.93, 0.93, 0.92])}.get(name, wall_col)
            albedos.append(np.broadcast_to(col.astype(np.float32), (len(t), 3)))
            owner.append(-1)
            kinds.append({"floor": KIND_FLOOR, "ceiling": KIND_WALL}.get(name, KIND_WALL))
    glass = [np.zeros(len(a), dtype=bool) for a in albedos]
    specular = [np.zeros(len(a), dtype=bool) for a in albedos]
    for i, obj in enumerate(scene.objects):
        v = obj.vertices_world().astype(np.float32)
        gid = rc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(obj.mesh.triangles.astype(np.uint32)))
        assert gid == len(owner)
        albedos.append(obj.mesh.tri_albedo)
        glass.append(np.zeros(len(obj.mesh.triangles), dtype=bool) if obj.mesh.tri_glass is None
                     else obj.mesh.tri_glass)
        specular.append(np.zeros(len(obj.mesh.triangles), dtype=bool) if obj.mesh.tri_specular is None
                        else obj.mesh.tri_specular)
        owner.append(i)
        kinds.append(KIND_OBJECT)
    tri_offset = np.concatenate([[0], np.cumsum([len(a) for a in albedos])])
    all_albedo = np.concatenate(albedos).astype(np.float32)
    owner_arr = np.array(owner + [-1], dtype=np.int32)  # last entry: miss
    n_geom = len(owner)
    lidar = None
    if lidar_rays is not None:
        lh = rc.cast_rays(o3d.core.Tensor(np.ascontiguousarray(lidar_rays, dtype=np.float32)))
        l_t = lh["t_hit"].numpy().astype(np.float64)
        l_gid = lh["geometry_ids"].numpy().astype(np.int64)
        l_ok = np.isfinite(l_t) & (l_gid < n_geom)
        l_gid = np.where(l_ok, l_gid, 0)
        l_tri = tri_offset[l_gid] + np.where(l_ok, lh["primitive_ids"].numpy().astype(np.int64), 0)
        l_cos = np.abs(np.sum(lh["primitive_normals"].numpy() * lidar_rays[:, 3:], -1))
        lidar = {
            "range_m": np.where(l_ok, l_t, np.inf),
            "obj_index": np.where(l_ok, owner_arr[l_gid], -1).astype(np.int32),
            "albedo": np.where(l_ok, all_albedo[l_tri].mean(axis=1), 0.0),
            "glass": l_ok & np.concatenate(glass)[l_tri],
            "cos_incidence": np.where(l_ok, l_cos, 0.0),
        }

    cols, rows = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    # float32 from here on: the rays are float32 for Open3D anyway, and it halves the memory traffic.
    dirs = cam.ray_dirs_world(cols, rows).astype(np.float32)  # (H, W, 3)
    rays = np.concatenate([np.broadcast_to(cam.C_w.astype(np.float32), dirs.shape), dirs], -1)
    hit = rc.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    normal = hit["primitive_normals"].numpy()
    valid = np.isfinite(t_hit) & (gid < n_geom)
    gid = np.where(valid, gid, n_geom)
    depth = np.where(valid, t_hit, 0.0).astype(np.float32)
    obj_index = owner_arr[gid]

    # Unoccluded coverage: every (ray, object) pair along the rays, counted once per ray. Only rays
    # inside some object's projected box can meet an object, so only those are listed.
    in_boxes = np.zeros((H, W), dtype=bool)
    for obj in scene.objects:
        box = projected_box(obj, cam)
        if box is not None:
            c0, r0 = (int(np.clip(np.floor(x), 0, n)) for x, n in ((box[0], W), (box[1], H)))
            c1, r1 = (int(np.clip(np.ceil(x) + 1, 0, n)) for x, n in ((box[2], W), (box[3], H)))
            in_boxes[r0:r1, c0:c1] = True
    subset = np.flatnonzero(in_boxes)
    # A boolean (object, ray) table dedupes the several hits of one ray on one object (entry, exit,
    # parts) far faster than np.unique on the pairs.
    covered = np.zeros((len(scene.objects), H * W), dtype=bool)
    if subset.size:  # Open3D's list_intersections crashes on an empty ray set (no object in view)
        lx = rc.list_intersections(o3d.core.Tensor(np.ascontiguousarray(rays.reshape(-1, 6)[subset])))
        ray_ids = subset[lx["ray_ids"].numpy().astype(np.int64)]
        lx_owner = owner_arr[np.minimum(lx["geometry_ids"].numpy().astype(np.int64), n_geom)]
        keep = lx_owner >= 0
        covered[lx_owner[keep], ray_ids[keep]] = True
    unoccluded = covered.sum(axis=1).astype(np.int64)

    # Shading: normals turned towards the camera, a ceiling point light with shadows, a little
    # headlight and ambient so that no face is black.
    dn = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    facing = np.sum(normal * dn, -1)
    normal = np.where(facing[..., None] > 0, -normal, normal)
    cos_inc = np.where(valid, np.abs(facing), 0.0).astype(np.float32)
    points = cam.C_w.astype(np.float32) + dirs * np.where(valid, t_hit, np.float32(0.0))[..., None]
    room = scene.room
    if street is not None:
        # Sunlight: a distant light, no falloff.
        to_light = np.broadcast_to((street.sun_dir * 1e4).astype(np.float32), points.shape)
    else:
        x0, x1 = room.floor_bounds()
        light = np.float32([
            rng.uniform(max(x0, -3.0), min(x1, 3.0)) * 0.5,
            rng.uniform(0.3, 0.7) * room.y_max,
            room.height_m - 0.15,
        ])
        to_light = light - points
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    lambert = np.clip(np.sum(normal * to_light / np.maximum(dist, 1e-6), -1), 0.0, 1.0)
    shadow_rays = np.concatenate([points + normal * 2e-3, to_light], -1).astype(np.float32)
    shadowed = rc.test_occlusions(o3d.core.Tensor(shadow_rays), tnear=1e-3, tfar=0.999).numpy()
    lit = lambert * np.where(shadowed, 0.25, 1.0)
    falloff = 1.0 if street is not None else 1.0 / (1.0 + 0.04 * dist[..., 0] ** 2)
    shade = 0.28 + 0.75 * lit * falloff + 0.18 * cos_inc

    tri = np.where(valid, tri_offset[np.minimum(gid, n_geom - 1)] + prim, 0)
    albedo = np.where(valid[..., None], all_albedo[tri], MISS_COLOUR)
    albedo_px = np.where(valid, albedo.mean(axis=-1), 0.0).astype(np.float32)
    specular_px = valid & np.concatenate(specular)[tri]
    # Procedural textures: floor planks or tiles, soft wall variation, grain on objects.
    texture = np.ones((H, W), dtype=np.float32)
    kind_px = np.array(kinds + [KIND_MISS], dtype=np.int8)[gid]
    on_floor = kind_px == KIND_FLOOR
    if street is not None and on_floor.any():
        # Asphalt and paving grain, and the dashed lane lines (3 m of paint every 12 m).
        p = points[on_floor]
        grain = 1.0 + 0.06 * _value_noise(p, rng.normal(0, 6.0, (4, 3)), rng.uniform(0, 2 * np.pi, 4))
        paint = np.zeros(len(p), dtype=bool)
        for xm in street.markings:
            paint |= (np.abs(p[:, 0] - xm) < 0.075) & (np.mod(p[:, 1], 12.0) < 3.0)
        texture[on_floor] = np.where(paint, 5.0, grain)
    elif on_floor.any():
        p = points[on_floor]
        if rng.random() < 0.5:
            plank_w = rng.uniform(0.12, 0.25)
            axis = int(rng.integers(2))
            idx = np.floor(p[:, axis] / plank_w).astype(np.int64)
            shades = rng.uniform(0.85, 1.12, 97)
            grain = 0.04 * np.sin(p[:, 1 - axis] * rng.uniform(6, 14) + idx * 1.7)
            texture[on_floor] = shades[idx % 97] + grain
        else:
            tile = rng.uniform(0.3, 0.6)
            ij = np.floor(p[:, :2] / tile).astype(np.int64)
            checker = (ij[:, 0] + ij[:, 1]) % 2
            grout = (np.abs(p[:, :2] / tile - np.round(p[:, :2] / tile)) * tile < 0.005).any(axis=1)
            texture[on_floor] = np.where(grout, 0.7, np.where(checker == 1, 0.92, 1.05))
    walls = kind_px == KIND_WALL
    if walls.any():
        texture[walls] = 1.0 + 0.03 * _value_noise(points[walls], rng.normal(0, 2.0, (3, 3)),
                                                     rng.uniform(0, 2 * np.pi, 3))
    objs = obj_index >= 0
    if objs.any():
        texture[objs] = 1.0 + 0.06 * _value_noise(points[objs], rng.normal(0, 12.0, (4, 3)),
                                                    rng.uniform(0, 2 * np.pi, 4))
    colour = albedo * (texture * shade)[..., None]
    colour = colour * 255.0 + rng.standard_normal(colour.shape, dtype=np.float32) * rgb_noise_std
    rgb = np.clip(np.round(colour), 0, 255).astype(np.uint8)
    return RenderOutput(depth, obj_index.astype(np.int32), cos_inc, rgb, unoccluded, lidar, albedo_px, specular_px)
