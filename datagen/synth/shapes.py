"""Triangle meshes of the synthetic object categories, built from cuboids and (truncated) cones.

Object frame (metres): ``u`` and ``v`` span the floor footprint, ``z`` points up, the base lies at
z = 0 and the axis-aligned bounding box of the mesh is centred on u = v = 0. Objects that have a
front (sofa, chair, cabinet, monitor, bed, shelf) face +v, so their back lies at v = -size_v / 2;
the scene layout uses that to put them against walls.

The GT box of an object is the axis-aligned box of its mesh in this frame: it spans
``size_u`` x ``size_v`` x ``size_z`` and is what the writer turns into a camera-frame Box3D
(local x along u spans L, local z along v spans W, local y = down spans H).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Rng = np.random.Generator
# One part: vertices (n, 3) object frame m, triangles (m, 3) indices into them, albedo RGB in [0, 1],
# optionally a fourth entry True for glass and a fifth True for a specular surface (a mirror, a
# screen: a structured-light sensor sees no depth there).
Part = tuple[np.ndarray, ...]


@dataclass(frozen=True)
class Support:
    """A horizontal surface of an object that small objects may stand on.

    ``z_m`` is its height above the object's base; ``rect_uv`` = (u0, u1, v0, v1) its extent in the
    object frame (m); ``clearance_m`` the free height above it (inf when open to the ceiling).
    """

    z_m: float
    rect_uv: tuple[float, float, float, float]
    clearance_m: float


@dataclass
class ObjectMesh:
    """A category instance in its object frame (see module docstring).

    vertices (N, 3) float64 m; triangles (M, 3) int32; tri_albedo (M, 3) float32 RGB in [0, 1];
    size_uvz (3,) = extent of the mesh along (u, v, z) in m; supports in the same frame;
    tri_glass (M,) bool, triangles of glass (a LiDAR beam mostly passes through), None = none;
    tri_specular (M,) bool, specular triangles (mirrors, screens), None = none.
    """

    category: str
    vertices: np.ndarray
    triangles: np.ndarray
    tri_albedo: np.ndarray
    size_uvz: np.ndarray
    supports: list[Support] = field(default_factory=list)
    tri_glass: np.ndarray | None = None
    tri_specular: np.ndarray | None = None


@dataclass(frozen=True)
class CategorySpec:
    """Size ranges (m, uniform draws) and placement rules of one category.

    ``size_u``, ``size_v``, ``size_z`` are the extents along the object-frame axes (the footprint's
    two sides and the height). ``round`` objects draw one diameter for u and v. ``on_floor`` /
    ``stackable``: where the layout may put it; ``on`` restricts the supporting categories;
    ``wall``: the layout may put its back (-v) against a wall. ``stacked_scale`` shrinks the
    footprint of an instance placed on another object (a box on a table is smaller than one on
    the floor). ``label``: the category the annotations carry when several specs draw variants of
    one (a floor lamp and a table lamp are both "lamp"; None = ``name``).
    """

    name: str
    supercategory: str
    size_u: tuple[float, float]
    size_v: tuple[float, float]
    size_z: tuple[float, float]
    builder: Callable[[float, float, float, Rng], tuple[list[Part], list[Support]]]
    round: bool = False
    on_floor: bool = True
    stackable: bool = False
    on: tuple[str, ...] = ()
    wall: bool = False
    stacked_scale: float = 1.0
    label: str | None = None

    @property
    def category(self) -> str:
        """The annotated category name."""
        return self.label or self.name

    def nominal_uvz(self) -> np.ndarray:
        """Midpoints of the size ranges, (3,) m along (u, v, z)."""
        return np.array([sum(self.size_u), sum(self.size_v), sum(self.size_z)]) / 2.0


# ---------------------------------------------------------------------------------------------
# Primitives


def cuboid(u0: float, u1: float, v0: float, v1: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned cuboid [u0, u1] x [v0, v1] x [z0, z1] (m) -> vertices (8, 3), triangles (12, 3)."""
    v = np.array(
        [[u, w, z] for z in (z0, z1) for w in (v0, v1) for u in (u0, u1)], dtype=np.float64
    )  # index = 4*iz + 2*iv + iu
    t = np.array(
        [
            [0, 2, 1], [1, 2, 3],  # bottom
            [4, 5, 6], [5, 7, 6],  # top
            [0, 1, 4], [1, 5, 4],  # v0 side
            [2, 6, 3], [3, 6, 7],  # v1 side
            [0, 4, 2], [2, 4, 6],  # u0 side
            [1, 3, 5], [3, 7, 5],  # u1 side
        ],
        dtype=np.int32,
    )
    return v, t


def cone(
    cu: float, cv: float, r0: float, r1: float, z0: float, z1: float, n: int = 24
) -> tuple[np.ndarray, np.ndarray]:
    """Capped truncated cone about a vertical axis at (cu, cv): radius r0 at z0, r1 at z1 (m).

    r0 == r1 gives a cylinder. Returns vertices (2n + 2, 3), triangles (4n, 3).
    """
    a = np.arange(n) * (2.0 * np.pi / n)
    ca, sa = np.cos(a), np.sin(a)
    bottom = np.stack([cu + r0 * ca, cv + r0 * sa, np.full(n, z0)], -1)
    top = np.stack([cu + r1 * ca, cv + r1 * sa, np.full(n, z1)], -1)
    v = np.concatenate([bottom, top, [[cu, cv, z0], [cu, cv, z1]]])
    i = np.arange(n)
    j = (i + 1) % n
    side = np.concatenate([np.stack([i, j, n + i], -1), np.stack([j, n + j, n + i], -1)])
    caps = np.concatenate(
        [np.stack([np.full(n, 2 * n), j, i], -1), np.stack([np.full(n, 2 * n + 1), n + i, n + j], -1)]
    )
    return v, np.concatenate([side, caps]).astype(np.int32)


def _part(geom: tuple[np.ndarray, np.ndarray], albedo: np.ndarray) -> Part:
    return geom[0], geom[1], np.asarray(albedo, dtype=np.float32)


def _jitter(rng: Rng, base: tuple[float, float, float], amount: float = 0.08) -> np.ndarray:
    """A colour near ``base`` (RGB in [0, 1])."""
    return np.clip(np.asarray(base) + rng.uniform(-amount, amount, 3), 0.02, 0.98)


def _pick(rng: Rng, palette: list[tuple[float, float, float]], amount: float = 0.06) -> np.ndarray:
    return _jitter(rng, palette[int(rng.integers(len(palette)))], amount)


WOODS = [(0.55, 0.38, 0.22), (0.70, 0.55, 0.38), (0.35, 0.24, 0.15), (0.82, 0.72, 0.55)]
FABRICS = [(0.25, 0.30, 0.45), (0.55, 0.20, 0.18), (0.40, 0.45, 0.30), (0.60, 0.58, 0.55), (0.20, 0.20, 0.22)]
PAINTS = [(0.85, 0.85, 0.82), (0.30, 0.35, 0.40), (0.65, 0.15, 0.12), (0.20, 0.45, 0.60), (0.90, 0.75, 0.30)]
METALS = [(0.55, 0.56, 0.58), (0.15, 0.15, 0.16), (0.75, 0.75, 0.72)]
CARDBOARD = [(0.66, 0.50, 0.32), (0.72, 0.58, 0.40), (0.60, 0.44, 0.28)]


# ---------------------------------------------------------------------------------------------
# Builders: (size_u, size_v, size_z, rng) -> (parts, supports); parts may not fill the full extent,
# the caller measures the real extent from the vertices.


def _box(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, CARDBOARD + PAINTS[:2])
    tape = np.clip(col * 0.8 + 0.15, 0, 1)
    body = _part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, 0, sz), col)
    # A tape strip across the lid gives the face some structure; it sits 1 mm proud.
    strip = _part(cuboid(-su / 2, su / 2, -0.025, 0.025, sz - 1e-3, sz + 1e-3), tape)
    return [body, strip], [Support(sz + 1e-3, (-su / 2, su / 2, -sv / 2, sv / 2), np.inf)]


def _cabinet(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, WOODS + PAINTS)
    dark = col * 0.6
    plinth = min(0.08, 0.1 * sz)
    door_t = min(0.02, 0.05 * sv)
    parts = [
        _part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2 - door_t, plinth, sz), col),
        _part(cuboid(-su / 2 + 0.02, su / 2 - 0.02, -sv / 2, sv / 2 - door_t - 0.02, 0, plinth), dark),
    ]
    n_doors = 2 if su > 0.7 else 1
    edges = np.linspace(-su / 2, su / 2, n_doors + 1)
    for k in range(n_doors):
        a, b = edges[k] + 0.005, edges[k + 1] - 0.005
        parts.append(_part(cuboid(a, b, sv / 2 - door_t, sv / 2, plinth + 0.005, sz - 0.005), col * 1.05))
        hu = b - 0.05 if k % 2 == 0 else a + 0.05
        hz = plinth + 0.75 * (sz - plinth)
        parts.append(_part(cuboid(hu - 0.01, hu + 0.01, sv / 2, sv / 2 + 0.015, hz - 0.06, hz + 0.06),
                           np.array(METALS[0])))
    return parts, [Support(sz, (-su / 2, su / 2, -sv / 2, sv / 2 - door_t), np.inf)]


def _bed(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    frame_col = _pick(rng, WOODS)
    sheet = _pick(rng, [(0.92, 0.92, 0.90), (0.70, 0.78, 0.88), (0.85, 0.80, 0.70)])
    head_t = min(0.06, 0.05 * sv)
    base_top = 0.3 * sz
    mattress_top = 0.55 * sz
    parts = [
        _part(cuboid(-su / 2, su / 2, -sv / 2 + head_t, sv / 2, 0.0, base_top), frame_col),
        _part(cuboid(-su / 2 + 0.02, su / 2 - 0.02, -sv / 2 + head_t, sv / 2 - 0.02, base_top, mattress_top),
              sheet),
        _part(cuboid(-su / 2, su / 2, -sv / 2, -sv / 2 + head_t, 0.0, sz), frame_col * 0.9),
    ]
    n_pillows = 2 if su > 1.2 else 1
    edges = np.linspace(-su / 2 + 0.08, su / 2 - 0.08, n_pillows + 1)
    ph = min(0.12, 0.9 * (sz - mattress_top))
    for k in range(n_pillows):
        parts.append(_part(cuboid(edges[k] + 0.03, edges[k + 1] - 0.03, -sv / 2 + head_t + 0.05,
                                  -sv / 2 + head_t + 0.05 + min(0.45, 0.25 * sv),
                                  mattress_top, mattress_top + ph), sheet * 1.04))
    return parts, []


def _table(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, WOODS + PAINTS[:2])
    top_t = min(0.04, 0.06 * sz)
    leg = min(0.06, 0.1 * min(su, sv))
    inset = 0.03
    parts = [_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, sz - top_t, sz), col)]
    for su_sign in (-1, 1):
        for sv_sign in (-1, 1):
            cu = su_sign * (su / 2 - inset - leg / 2)
            cv = sv_sign * (sv / 2 - inset - leg / 2)
            parts.append(_part(cuboid(cu - leg / 2, cu + leg / 2, cv - leg / 2, cv + leg / 2, 0, sz - top_t),
                               col * 0.8))
    return parts, [Support(sz, (-su / 2, su / 2, -sv / 2, sv / 2), np.inf)]


def _chair(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, WOODS + METALS[1:2])
    cushion = _pick(rng, FABRICS)
    seat_z = 0.48 * sz
    seat_t = min(0.05, 0.08 * sz)
    leg = min(0.04, 0.1 * min(su, sv))
    back_t = min(0.04, 0.1 * sv)
    parts = [_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, seat_z - seat_t, seat_z), cushion)]
    for su_sign in (-1, 1):
        for sv_sign in (-1, 1):
            cu = su_sign * (su / 2 - leg / 2 - 0.01)
            cv = sv_sign * (sv / 2 - leg / 2 - 0.01)
            leg_box = cuboid(cu - leg / 2, cu + leg / 2, cv - leg / 2, cv + leg / 2, 0, seat_z - seat_t)
            parts.append(_part(leg_box, col))
    # Back rest: two posts and a panel, behind the seat's -v edge.
    for su_sign in (-1, 1):
        cu = su_sign * (su / 2 - leg / 2 - 0.01)
        parts.append(_part(cuboid(cu - leg / 2, cu + leg / 2, -sv / 2, -sv / 2 + back_t, seat_z, sz), col))
    parts.append(_part(cuboid(-su / 2 + 0.01, su / 2 - 0.01, -sv / 2, -sv / 2 + back_t,
                              seat_z + 0.45 * (sz - seat_z), sz), cushion))
    return parts, []


def _sofa(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    fabric = _pick(rng, FABRICS)
    arm_w = min(0.18, 0.1 * su)
    back_t = min(0.22, 0.25 * sv)
    seat_z = 0.5 * sz
    feet_z = min(0.06, 0.08 * sz)
    parts = [
        _part(cuboid(-su / 2 + arm_w, su / 2 - arm_w, -sv / 2 + back_t, sv / 2, feet_z, seat_z), fabric),
        _part(cuboid(-su / 2, su / 2, -sv / 2, -sv / 2 + back_t, feet_z, sz), fabric * 0.92),
        _part(cuboid(-su / 2, -su / 2 + arm_w, -sv / 2 + back_t, sv / 2, feet_z, 0.72 * sz), fabric * 0.95),
        _part(cuboid(su / 2 - arm_w, su / 2, -sv / 2 + back_t, sv / 2, feet_z, 0.72 * sz), fabric * 0.95),
    ]
    foot = 0.05
    for su_sign in (-1, 1):
        for sv_sign in (-1, 1):
            cu, cv = su_sign * (su / 2 - 0.06), sv_sign * (sv / 2 - 0.06)
            parts.append(_part(cuboid(cu - foot / 2, cu + foot / 2, cv - foot / 2, cv + foot / 2, 0, feet_z),
                               np.array(WOODS[2])))
    return parts, []


def _shelf(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, WOODS + PAINTS[:1])
    t = min(0.025, 0.05 * su)
    back_t = 0.008
    plinth = min(0.06, 0.05 * sz)
    parts = [
        _part(cuboid(-su / 2, -su / 2 + t, -sv / 2, sv / 2, 0, sz), col),
        _part(cuboid(su / 2 - t, su / 2, -sv / 2, sv / 2, 0, sz), col),
        _part(cuboid(-su / 2 + t, su / 2 - t, -sv / 2, sv / 2, sz - t, sz), col),
        _part(cuboid(-su / 2 + t, su / 2 - t, -sv / 2, -sv / 2 + back_t, plinth, sz - t), col * 0.85),
        _part(cuboid(-su / 2 + t, su / 2 - t, -sv / 2, sv / 2, 0, plinth), col * 0.9),
    ]
    n_boards = int(np.clip(round((sz - plinth) / 0.35), 2, 6))
    levels = np.linspace(plinth, sz - t, n_boards + 1)  # tops of the boards the compartments rest on
    supports = [Support(sz, (-su / 2, su / 2, -sv / 2, sv / 2), np.inf)]
    inner = (-su / 2 + t, su / 2 - t, -sv / 2 + back_t, sv / 2)
    for k in range(n_boards):
        floor_z = levels[k]
        if k > 0:
            parts.append(_part(cuboid(inner[0], inner[1], inner[2], inner[3], floor_z - t, floor_z), col))
        ceil_z = levels[k + 1] - (t if k + 1 < n_boards else 0.0)
        # Half of the compartments hold a row of books (part of the shelf's mesh); the rest stay free
        # for stacked objects.
        if rng.random() < 0.5 and ceil_z - floor_z > 0.12:
            u = inner[0] + 0.01
            while u < inner[1] - 0.03:
                bw = float(rng.uniform(0.02, 0.05))
                bh = float(rng.uniform(0.55, 0.9)) * (ceil_z - floor_z)
                bd = float(rng.uniform(0.6, 0.95)) * (inner[3] - inner[2])
                if u + bw > inner[1] - 0.005:
                    break
                parts.append(_part(cuboid(u, u + bw, inner[2], inner[2] + bd, floor_z, floor_z + bh),
                                   _pick(rng, PAINTS + FABRICS, 0.1)))
                u += bw + float(rng.uniform(0.0, 0.01))
        else:
            supports.append(Support(float(floor_z), inner, float(ceil_z - floor_z)))
    return parts, supports


def _lamp(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    metal = _pick(rng, METALS)
    shade = _pick(rng, [(0.95, 0.92, 0.82), (0.90, 0.90, 0.90), (0.85, 0.70, 0.50)])
    r = min(su, sv) / 2
    pole_r = max(0.008, 0.06 * r)
    shade_z0 = sz - max(0.15, 0.18 * sz)
    parts = [
        _part(cone(0, 0, 0.75 * r, 0.7 * r, 0, min(0.03, 0.05 * sz)), metal),
        _part(cone(0, 0, pole_r, pole_r, 0, shade_z0 + 0.02), metal),
        _part(cone(0, 0, r, 0.65 * r, shade_z0, sz), shade),
    ]
    return parts, []


def _trash_can(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, METALS + PAINTS)
    r = min(su, sv) / 2
    return [
        _part(cone(0, 0, 0.85 * r, r, 0, 0.95 * sz), col),
        _part(cone(0, 0, r, r, 0.95 * sz, sz), col * 0.8),
    ], []


def _bottle(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    glass = _pick(rng, [(0.20, 0.45, 0.25), (0.55, 0.35, 0.15), (0.75, 0.85, 0.90), (0.85, 0.2, 0.2)])
    r = min(su, sv) / 2
    return [
        _part(cone(0, 0, r, r, 0, 0.62 * sz, 16), glass),
        _part(cone(0, 0, r, 0.35 * r, 0.62 * sz, 0.8 * sz, 16), glass),
        _part(cone(0, 0, 0.35 * r, 0.35 * r, 0.8 * sz, 0.95 * sz, 12), glass),
        _part(cone(0, 0, 0.38 * r, 0.38 * r, 0.95 * sz, sz, 12), _pick(rng, METALS + PAINTS)),
    ], []


def _cup(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, PAINTS + [(0.95, 0.95, 0.95)])
    # Body of diameter sv; the handle reaches out along +u to the full extent su.
    r = sv / 2
    handle = max(0.012, su - sv)
    return [
        _part(cone(-handle / 2, 0, 0.9 * r, r, 0, sz, 20), col),
        _part(cuboid(-handle / 2 + r - 0.004, -handle / 2 + r + handle, -0.006, 0.006, 0.25 * sz, 0.8 * sz),
              col),
    ], []


def _monitor(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    body = _pick(rng, METALS[1:] + [(0.12, 0.12, 0.13)])
    screen_t = min(0.03, 0.2 * sv)
    screen_z0 = 0.3 * sz
    stand_w = min(0.25, 0.4 * su)
    parts = [
        _part(cuboid(-stand_w / 2, stand_w / 2, -sv / 2, sv / 2, 0, 0.015), body),
        _part(cuboid(-0.025, 0.025, -sv / 2 + 0.01, -sv / 2 + 0.03, 0.015, screen_z0 + 0.05), body),
        _part(cuboid(-su / 2, su / 2, -sv / 2 + 0.03, -sv / 2 + 0.03 + screen_t, screen_z0, sz), body),
        # The display: a dark panel 1 mm in front of the bezel.
        _part(cuboid(-su / 2 + 0.012, su / 2 - 0.012, -sv / 2 + 0.03 + screen_t, -sv / 2 + 0.031 + screen_t,
                     screen_z0 + 0.012, sz - 0.012), np.array([0.04, 0.05, 0.08])),
    ]
    return parts, []


CATEGORIES: tuple[CategorySpec, ...] = (
    CategorySpec("box", "container", (0.25, 0.6), (0.2, 0.45), (0.15, 0.45), _box, stackable=True,
                 on=("table", "cabinet", "shelf"), stacked_scale=0.6),
    CategorySpec("cabinet", "furniture", (0.5, 1.2), (0.4, 0.6), (0.7, 1.2), _cabinet, wall=True),
    CategorySpec("bed", "furniture", (0.9, 1.8), (1.9, 2.2), (0.8, 1.1), _bed, wall=True),
    CategorySpec("table", "furniture", (0.8, 1.6), (0.6, 0.9), (0.7, 0.78), _table),
    CategorySpec("chair", "furniture", (0.4, 0.52), (0.4, 0.52), (0.8, 1.0), _chair),
    CategorySpec("sofa", "furniture", (1.5, 2.2), (0.8, 0.95), (0.75, 0.9), _sofa, wall=True),
    CategorySpec("shelf", "furniture", (0.6, 1.0), (0.28, 0.4), (1.1, 2.0), _shelf, wall=True),
    CategorySpec("lamp", "appliance", (0.3, 0.5), (0.3, 0.5), (1.4, 1.8), _lamp, round=True),
    CategorySpec("trash can", "container", (0.22, 0.4), (0.22, 0.4), (0.3, 0.6), _trash_can, round=True),
    CategorySpec("bottle", "kitchenware", (0.06, 0.09), (0.06, 0.09), (0.2, 0.32), _bottle, round=True,
                 on_floor=False, stackable=True, on=("table", "cabinet", "shelf")),
    CategorySpec("cup", "kitchenware", (0.1, 0.13), (0.07, 0.09), (0.08, 0.12), _cup, on_floor=False,
                 stackable=True, on=("table", "cabinet", "shelf")),
    CategorySpec("monitor", "electronics", (0.45, 0.7), (0.15, 0.22), (0.35, 0.5), _monitor, on_floor=False,
                 stackable=True, on=("table",)),
)
CATEGORY_BY_NAME: dict[str, CategorySpec] = {c.name: c for c in CATEGORIES}


def draw_size(spec: CategorySpec, rng: Rng, wide_factor: tuple[float, float] | None) -> np.ndarray:
    """Extents (3,) m along (u, v, z).

    ``wide_factor`` None: uniform in the category's ranges. (lo, hi): the nominal size (range
    midpoints) times an independent log-uniform factor in [lo, hi] per axis.
    """
    if wide_factor is None:
        s = np.array([rng.uniform(*spec.size_u), rng.uniform(*spec.size_v), rng.uniform(*spec.size_z)])
    else:
        lo, hi = np.log(wide_factor[0]), np.log(wide_factor[1])
        s = spec.nominal_uvz() * np.exp(rng.uniform(lo, hi, 3))
    if spec.round:
        s[1] = s[0]
    return s


def build_object(spec: CategorySpec, size_uvz: np.ndarray, rng: Rng) -> ObjectMesh:
    """Mesh of one instance, re-centred so its bounding box is centred on u = v = 0 with base z = 0."""
    parts, supports = spec.builder(float(size_uvz[0]), float(size_uvz[1]), float(size_uvz[2]), rng)
    verts, tris, albedo, glass, specular = [], [], [], [], []
    offset = 0
    for part in parts:
        v, t, col = part[:3]
        verts.append(v)
        tris.append(t + offset)
        albedo.append(np.broadcast_to(np.clip(col, 0.0, 1.0), (len(t), 3)))
        glass.append(np.full(len(t), len(part) > 3 and bool(part[3])))
        specular.append(np.full(len(t), len(part) > 4 and bool(part[4])))
        offset += len(v)
    V = np.concatenate(verts)
    lo, hi = V.min(0), V.max(0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    V = V + shift
    moved = [
        Support(s.z_m + shift[2], (s.rect_uv[0] + shift[0], s.rect_uv[1] + shift[0],
                                   s.rect_uv[2] + shift[1], s.rect_uv[3] + shift[1]), s.clearance_m)
        for s in supports
    ]
    return ObjectMesh(
        category=spec.name,
        vertices=V,
        triangles=np.concatenate(tris).astype(np.int32),
        tri_albedo=np.concatenate(albedo).astype(np.float32),
        size_uvz=hi - lo,
        supports=moved,
        tri_glass=np.concatenate(glass) if any(g.any() for g in glass) else None,
        tri_specular=np.concatenate(specular) if any(g.any() for g in specular) else None,
    )
