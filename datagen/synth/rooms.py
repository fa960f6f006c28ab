"""Furnished rooms of the ``indoor`` preset: bedrooms, living rooms, studies and dining rooms.

World and object frames as in :mod:`datagen.synth.scene`. A scene draws a room type, then the
pieces that room holds (:data:`ROOM_TYPES`: each piece with its probability and count), lays the
large ones out first (beds, sofas, dressers, bookcases and desks mostly against a wall), puts night
stands beside the bed's head and chairs at a table's sides, then the stacked pieces (table lamps
on night stands, dressers, tables and desks; monitors on desks and tables) and finally the clutter
that is never annotated (rugs, pictures on the walls, plants, boxes, books and mugs on tables).
Placement modes of the annotated floor pieces (edge / behind / wall / free) are those of
:func:`datagen.synth.scene.sample_scene`, steered by the writer towards the preset's share targets.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from datagen.synth.furniture import CLUTTER_BY_NAME, INDOOR_CATEGORY_BY_NAME
from datagen.synth.presets import SynthPreset
from datagen.synth.scene import (
    FOOTPRINT_MARGIN_M,
    TRIES_PER_OBJECT,
    PlacedObject,
    Room,
    Scene,
    _fits,
    _place_stacked,
    _propose_floor,
    clip_box,
    projected_box,
    rects_overlap,
    sample_camera,
    truncation_of,
)
from datagen.synth.shapes import CategorySpec, build_object, draw_size

Rng = np.random.Generator

# Room type -> (probability, [(piece, probability, (min, max) count)]). Stacked pieces (table lamp,
# monitor) find a host among the placed ones or are skipped.
ROOM_TYPES: dict[str, tuple[float, list[tuple[str, float, tuple[int, int]]]]] = {
    "bedroom": (0.45, [("bed", 1.0, (1, 1)), ("night stand", 0.9, (1, 2)), ("dresser", 0.7, (1, 1)),
                      ("table lamp", 0.8, (1, 2)), ("chair", 0.5, (1, 2)), ("ottoman", 0.4, (1, 1)),
                      ("floor lamp", 0.4, (1, 1)), ("bookcase", 0.3, (1, 1)), ("desk", 0.2, (1, 1))]),
    "living room": (0.25, [("sofa", 1.0, (1, 2)), ("coffee table", 0.8, (1, 1)), ("chair", 0.6, (1, 2)),
                          ("floor lamp", 0.6, (1, 1)), ("ottoman", 0.4, (1, 1)), ("bookcase", 0.5, (1, 1)),
                          ("dresser", 0.2, (1, 1)), ("table lamp", 0.3, (1, 1))]),
    "study": (0.2, [("desk", 1.0, (1, 1)), ("monitor", 0.9, (1, 2)), ("chair", 0.9, (1, 2)),
                    ("bookcase", 0.6, (1, 2)), ("table lamp", 0.4, (1, 1)), ("floor lamp", 0.3, (1, 1)),
                    ("sofa", 0.2, (1, 1)), ("night stand", 0.2, (1, 1))]),
    "dining room": (0.1, [("dining table", 1.0, (1, 1)), ("chair", 1.0, (2, 4)), ("dresser", 0.4, (1, 1)),
                          ("floor lamp", 0.3, (1, 1)), ("bookcase", 0.3, (1, 1)), ("table lamp", 0.3, (1, 1))]),
}
# Clutter per scene: (piece, probability, (min, max) count).
CLUTTER_DRAWS: list[tuple[str, float, tuple[int, int]]] = [
    ("rug", 0.5, (1, 1)), ("picture", 0.7, (1, 3)), ("plant", 0.35, (1, 2)), ("floor box", 0.35, (1, 2)),
    ("books", 0.5, (1, 3)), ("mug", 0.35, (1, 2)),
]
# Pieces that go beside another: night stands at a bed's head, chairs at a table's sides.
BESIDE = {"night stand": ("bed",), "chair": ("dining table", "desk", "coffee table")}
P_BESIDE = {"night stand": 0.85, "chair": 0.6}
# Pieces whose back goes against a wall with this probability (else the preset's p_wall).
P_WALL = {"bed": 0.9, "dresser": 0.85, "bookcase": 0.9, "desk": 0.7, "sofa": 0.6}
# A piece against a wall stands where the room puts it: the view may cut up to this share of its
# projected box (the scene layout's default, ``truncated_above``, would leave large pieces only
# far away).
WALL_MAX_TRUNCATION = 0.3
# No annotated room piece is cut by the view by more than this share of its projected box (edge
# mode included): heavier cuts leave a sliver that real indoor sets mark as ignored.
ROOM_MAX_TRUNCATION = 0.5
# Where a mode finds no spot: a room's pieces end up seen cut by the view rather than left out.
ROOM_FALLBACK_MODES: dict[str, tuple[str, ...]] = {
    "free": ("wall", "behind", "edge"), "wall": ("free", "behind", "edge"), "behind": ("free", "edge"),
    "edge": ("free",),
}


def _draw_pieces(rng: Rng, table: list[tuple[str, float, tuple[int, int]]]) -> list[str]:
    out: list[str] = []
    for name, p, (lo, hi) in table:
        if rng.random() < p:
            out += [name] * int(rng.integers(lo, hi + 1))
    return out


def _propose_beside(spec: CategorySpec, mesh, host: PlacedObject, rng: Rng) -> PlacedObject | None:
    """A placement of ``mesh`` next to ``host``: a night stand left or right of a bed's head (same
    yaw, back in line with the headboard), a chair at a random side of a table, facing it."""
    A = host.axes_world()[:2, :2]
    hu, hv = host.mesh.size_uvz[:2] / 2
    su, sv = mesh.size_uvz[:2] / 2
    gap = float(rng.uniform(0.05, 0.15))
    if host.spec.name == "bed":
        side = 1.0 if rng.random() < 0.5 else -1.0
        local = np.array([side * (hu + su + gap), -hv + sv])
        yaw = host.yaw_rad
    else:
        k = int(rng.integers(4))
        along = float(rng.uniform(-0.3, 0.3))
        if k < 2:  # the table's +-v sides
            s = 1.0 if k == 0 else -1.0
            local = np.array([along * hu, s * (hv + sv + gap)])
            face = np.array([0.0, -s])
        else:
            s = 1.0 if k == 2 else -1.0
            local = np.array([s * (hu + sv + gap), along * hv])
            face = np.array([-s, 0.0])
        d = A @ face  # world direction the chair's front (+v) points to
        yaw = float(np.arctan2(-d[0], d[1])) + float(rng.uniform(-0.15, 0.15))
    p = host.base_w[:2] + A @ local
    return PlacedObject(spec, mesh, np.array([p[0], p[1], 0.0]), yaw, "beside")


def _cut_at_most(obj: PlacedObject, scene: Scene, max_truncation: float) -> bool:
    """The view cuts at most ``max_truncation`` of the object's projected box."""
    proj = projected_box(obj, scene.camera)
    return proj is not None and truncation_of(proj, scene.camera.width, scene.camera.height) <= max_truncation


def _fits_beside(obj: PlacedObject, scene: Scene, others: list[PlacedObject]) -> bool:
    """Inside the room, clear of the others, in front of the camera and cut by the view by at most
    WALL_MAX_TRUNCATION (a piece beside another is where the room puts it)."""
    fp = obj.footprint(FOOTPRINT_MARGIN_M / 2)
    x0, x1 = scene.room.floor_bounds()
    m = FOOTPRINT_MARGIN_M / 2
    if fp[:, 0].min() < x0 + m or fp[:, 0].max() > x1 - m or fp[:, 1].min() < scene.room.y_min + m:
        return False
    if fp[:, 1].max() > scene.room.y_max - m:
        return False
    if any(rects_overlap(fp, o.footprint(FOOTPRINT_MARGIN_M / 2)) for o in others):
        return False
    rel = (scene.camera.C_w[:2] - obj.base_w[:2]) @ obj.axes_world()[:2, :2]
    if np.all(np.abs(rel) < obj.mesh.size_uvz[:2] / 2 + 0.3):
        return False
    proj = projected_box(obj, scene.camera)
    return proj is not None and truncation_of(proj, scene.camera.width, scene.camera.height) <= WALL_MAX_TRUNCATION


def _place_clutter(spec: CategorySpec, mesh, scene: Scene, rng: Rng,
                   floor_objs: list[PlacedObject]) -> PlacedObject | None:
    """Clutter: rugs anywhere on the floor in view (under furniture too), pictures on a wall,
    floor pieces clear of the others; books and mugs on a host's top."""
    cam = scene.camera
    room = scene.room
    x0, x1 = room.floor_bounds()
    for _ in range(TRIES_PER_OBJECT):
        if spec.name == "picture":
            lines = room.wall_lines()
            q, n = lines[int(rng.integers(len(lines)))]
            t = np.array([-n[1], n[0]])
            span = (x1 - x0) if abs(n[1]) > 0.5 else (room.y_max - room.y_min)
            c = q + t * float(rng.uniform(-0.45, 0.45)) * span
            if abs(n[0]) > 0.5:  # a side wall: along y
                c = np.array([q[0], float(rng.uniform(room.y_min + 0.5, room.y_max - 0.5))])
            base = np.array([c[0] + n[0] * (mesh.size_uvz[1] / 2 + 0.002), c[1] + n[1] * (mesh.size_uvz[1] / 2 + 0.002),
                             float(rng.uniform(1.0, 1.8))])
            if base[2] + mesh.size_uvz[2] > room.height_m - 0.1:
                continue
            obj = PlacedObject(spec, mesh, base, float(np.arctan2(-n[0], n[1])), "clutter", annotated=False)
            if projected_box(obj, cam) is not None:
                return obj
            continue
        if not spec.on_floor:
            obj = _place_stacked(spec, mesh, scene, rng)
            if obj is not None:
                obj.annotated = False
            return obj
        r = float(rng.uniform(1.0, min(7.0, room.y_max)))
        ang = float(rng.uniform(-0.6, 0.6)) + np.deg2rad(cam.yaw_deg)
        p = cam.C_w[:2] + r * np.array([-np.sin(ang), np.cos(ang)])
        obj = PlacedObject(spec, mesh, np.array([p[0], p[1], 0.0]), float(rng.uniform(0, 2 * np.pi)), "clutter",
                           annotated=False)
        fp = obj.footprint(0.02)
        if fp[:, 0].min() < x0 or fp[:, 0].max() > x1 or fp[:, 1].min() < room.y_min or fp[:, 1].max() > room.y_max:
            continue
        if spec.name != "rug" and any(rects_overlap(fp, o.footprint(0.02)) for o in floor_objs):
            continue
        rel = (cam.C_w[:2] - obj.base_w[:2]) @ obj.axes_world()[:2, :2]
        if spec.name != "rug" and np.all(np.abs(rel) < obj.mesh.size_uvz[:2] / 2 + 0.3):
            continue
        return obj
    return None


def sample_room_scene(
    rng: Rng, preset: SynthPreset, width: int, height: int, p_edge: float, p_behind: float
) -> Scene:
    """A random furnished room: camera, room type, its pieces (floor, beside, stacked), clutter.

    ``p_edge`` / ``p_behind``: probabilities of the edge / behind placement modes of the floor
    pieces (steered by the writer). Returns the Scene; ``scene.attempted`` counts the annotated
    pieces tried, ``scene.failed`` those without a spot.
    """
    cam = sample_camera(rng, preset, width, height)
    names = list(ROOM_TYPES)
    kind = names[int(rng.choice(len(names), p=np.array([ROOM_TYPES[n][0] for n in names])))]
    pieces = _draw_pieces(rng, ROOM_TYPES[kind][1])
    specs = [INDOOR_CATEGORY_BY_NAME[n] for n in pieces]
    floor_meshes = [(s, build_object(s, draw_size(s, rng, preset.size_factor), rng)) for s in specs if s.on_floor]
    stacked = [s for s in specs if not s.on_floor]
    tallest = max((m.size_uvz[2] for _, m in floor_meshes), default=1.0)
    largest = max((max(m.size_uvz[:2]) for _, m in floor_meshes), default=1.0)
    room = Room(
        x_min=-max(rng.uniform(1.5, 3.0), 0.6 * largest + 0.5),
        x_max=max(rng.uniform(1.5, 3.0), 0.6 * largest + 0.5),
        y_min=-0.8,
        y_max=max(rng.uniform(2.6, 5.0), 1.1 * largest + 1.2),
        height_m=max(rng.uniform(2.4, 3.0), tallest + 0.5),
        walls=("back", "left", "right") if rng.random() < 0.7 else (("back", "left"), ("back", "right"))[
            int(rng.integers(2))],
    )
    scene = Scene(cam, room)
    # Beside pieces wait for their host; the rest go largest first.
    beside = [sm for sm in floor_meshes if sm[0].name in BESIDE and rng.random() < P_BESIDE[sm[0].name]]
    alone = [sm for sm in floor_meshes if not any(sm is b for b in beside)]
    alone.sort(key=lambda sm: -float(sm[1].size_uvz[0] * sm[1].size_uvz[1]))
    placed: list[PlacedObject] = []
    placed_boxes: list[np.ndarray] = []
    wall_preset = dataclasses.replace(preset, truncated_above=WALL_MAX_TRUNCATION)

    def add(obj: PlacedObject) -> None:
        scene.objects.append(obj)
        placed.append(obj)
        proj = projected_box(obj, cam)
        assert proj is not None
        placed_boxes.append(clip_box(proj, cam.width, cam.height))

    for spec, mesh in alone:
        scene.attempted += 1
        r = rng.random(3)
        if spec.wall and r[0] < P_WALL.get(spec.name, preset.p_wall):
            mode = "wall"
        elif placed and r[1] < p_behind:
            mode = "behind"
        elif r[2] < p_edge:
            mode = "edge"
        else:
            mode = "free"
        cand = None
        for m in (mode, *ROOM_FALLBACK_MODES[mode]):
            if (m == "wall" and not spec.wall) or (m == "behind" and not placed):
                continue
            for _ in range(TRIES_PER_OBJECT):
                cand = _propose_floor(spec, mesh, scene, rng, m, placed)
                fit_preset = wall_preset if m == "wall" else preset
                if cand is not None and _fits(cand, scene, placed, placed_boxes, fit_preset) and _cut_at_most(
                        cand, scene, ROOM_MAX_TRUNCATION):
                    break
                cand = None
            if cand is not None:
                break
        if cand is None:
            scene.failed.append((spec.name, mode))
            continue
        add(cand)
    for spec, mesh in beside:
        scene.attempted += 1
        hosts = [o for o in placed if o.spec.name in BESIDE[spec.name]]
        cand = None
        for _ in range(TRIES_PER_OBJECT if hosts else 0):
            c = _propose_beside(spec, mesh, hosts[int(rng.integers(len(hosts)))], rng)
            if c is not None and _fits_beside(c, scene, placed):
                cand = c
                break
        if cand is None:  # no host or no room beside it: anywhere, as any piece
            for _ in range(TRIES_PER_OBJECT):
                c = _propose_floor(spec, mesh, scene, rng, "free", placed)
                if c is not None and _fits(c, scene, placed, placed_boxes, preset) and _cut_at_most(
                        c, scene, ROOM_MAX_TRUNCATION):
                    cand = c
                    break
        if cand is None:
            scene.failed.append((spec.name, "beside"))
            continue
        add(cand)
    for spec in stacked:
        scene.attempted += 1
        cand = _place_stacked(spec, build_object(spec, draw_size(spec, rng, preset.size_factor), rng), scene, rng)
        if cand is None:
            scene.failed.append((spec.name, "stacked"))
        else:
            scene.objects.append(cand)
    for name in _draw_pieces(rng, CLUTTER_DRAWS):
        spec = CLUTTER_BY_NAME[name]
        obj = _place_clutter(spec, build_object(spec, draw_size(spec, rng, None), rng), scene, rng, placed)
        if obj is not None:
            scene.objects.append(obj)
            if obj.support is None and name not in ("rug", "picture"):
                placed.append(obj)
    return scene
