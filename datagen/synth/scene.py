"""Random camera, room and object layout of one synthetic scene.

World frame (metres): X and Y span the floor, Z points up, the floor is Z = 0 and the camera
stands above the origin. Camera frame: OpenCV (x right, y down, z forward), as everywhere in
datagen; ``Camera.R_wc`` holds the camera axes in world coordinates (its columns), so
``p_cam = R_wc.T @ (p_world - C_w)`` and gravity in the camera frame is ``R_wc.T @ (0, 0, -1)``.

Objects stand on the floor or on a support surface of another object; footprints (the object's
bounding rectangle on the floor, with a margin) never overlap, so meshes do not interpenetrate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datagen.geometry.boxes import box_corners
from datagen.synth.presets import SynthPreset
from datagen.synth.shapes import (
    CATEGORIES,
    CATEGORY_BY_NAME,
    CategorySpec,
    ObjectMesh,
    build_object,
    draw_size,
)

Rng = np.random.Generator
UP = np.array([0.0, 0.0, 1.0])
# Objects keep this far (m) from each other and from walls.
FOOTPRINT_MARGIN_M = 0.04
# Every GT box corner must lie at least this far (m) in front of the camera: a box reaching behind
# the image plane has no meaningful projection.
NEAR_M = 0.3
TRIES_PER_OBJECT = 60
# Floor space (m) kept free around the camera's foot point.
CAMERA_CLEARANCE_M = 0.3
# Category / size redraws for a stacked object that finds no room.
STACK_ROUNDS = 4
# Where a placement mode finds no spot, the object tries these next. The writer's steering
# absorbs the resulting shift of the shares.
FALLBACK_MODES: dict[str, tuple[str, ...]] = {
    "free": ("wall", "behind"), "wall": ("free", "behind"), "behind": ("free",), "edge": (),
}
# A "free" object's image box may overlap another's by at most this share of the smaller box, so
# free objects are rarely occluded and the behind mode controls the occluded share.
FREE_MAX_OVERLAP = 0.05
# A "behind" object's image box must overlap another's by at least this share of the smaller box.
BEHIND_MIN_OVERLAP = 0.25


@dataclass
class Camera:
    """Pinhole camera. K (3, 3) px; R_wc (3, 3) camera axes in world (columns); C_w (3,) centre, m."""

    K: np.ndarray
    R_wc: np.ndarray
    C_w: np.ndarray
    width: int
    height: int
    pitch_deg: float
    roll_deg: float
    yaw_deg: float

    @property
    def gravity_cam(self) -> np.ndarray:
        """Unit vector (3,) pointing down, camera frame."""
        return self.R_wc.T @ -UP

    def to_cam(self, p_w: np.ndarray) -> np.ndarray:
        """World points (..., 3) m -> camera frame (..., 3) m."""
        return (np.asarray(p_w) - self.C_w) @ self.R_wc

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Camera points (..., 3) m with z > 0 -> pixels (..., 2)."""
        q = np.asarray(p_cam) @ self.K.T
        return q[..., :2] / q[..., 2:3]

    def ray_dirs_world(self, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Directions (..., 3) in world of the rays through pixel centres (cols, rows); each has
        camera-frame z = 1, so the hit distance in units of the direction is the depth z (m)."""
        K = self.K
        x = (np.asarray(cols, dtype=np.float64) - K[0, 2]) / K[0, 0]
        y = (np.asarray(rows, dtype=np.float64) - K[1, 2]) / K[1, 1]
        d_cam = np.stack([x, y, np.ones_like(x)], -1)
        return d_cam @ self.R_wc.T


def camera_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R_wc (3, 3): yaw about world Z, then pitch down about camera x, then roll about camera z."""
    ya, pa, ra = np.deg2rad([yaw_deg, pitch_deg, roll_deg])
    right = np.array([np.cos(ya), np.sin(ya), 0.0])
    fwd = np.array([-np.sin(ya), np.cos(ya), 0.0])
    z = np.cos(pa) * fwd - np.sin(pa) * UP
    y = -np.sin(pa) * fwd - np.cos(pa) * UP
    x = right
    x, y = np.cos(ra) * x + np.sin(ra) * y, -np.sin(ra) * x + np.cos(ra) * y
    return np.stack([x, y, z], -1)


CAMERA_REDRAWS = 100  # pose draws per camera when the preset asks for a floor in view


def sample_camera(rng: Rng, preset: SynthPreset, width: int, height: int) -> Camera:
    """Random pose and intrinsics within the preset's ranges. With ``preset.floor_view_max_m``, the
    pose (pitch, roll, yaw) is drawn again until the bottom row's centre meets the floor within it."""
    h = rng.uniform(*preset.camera_height_m)
    pitch = rng.uniform(*preset.pitch_deg)
    roll = rng.uniform(-preset.roll_deg, preset.roll_deg)
    yaw = rng.uniform(-preset.yaw_deg, preset.yaw_deg)
    f = rng.uniform(*preset.focal_ratio) * width
    cx = (width - 1) / 2 + (preset.principal_offset[0] + rng.uniform(-1, 1) * preset.principal_jitter) * width
    cy = (height - 1) / 2 + (preset.principal_offset[1] + rng.uniform(-1, 1) * preset.principal_jitter) * height
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def make() -> Camera:
        return Camera(K, camera_rotation(yaw, pitch, roll), np.array([0.0, 0.0, h]), width, height,
                      float(pitch), float(roll), float(yaw))

    cam = make()
    if preset.floor_view_max_m is None:
        return cam
    for _ in range(CAMERA_REDRAWS):
        if _ground_distance(cam, cx, height - 1) <= preset.floor_view_max_m:
            return cam
        pitch = rng.uniform(*preset.pitch_deg)
        roll = rng.uniform(-preset.roll_deg, preset.roll_deg)
        yaw = rng.uniform(-preset.yaw_deg, preset.yaw_deg)
        cam = make()
    raise ValueError(f"synth preset: no camera pose in {CAMERA_REDRAWS} draws sees the floor within "
                     f"{preset.floor_view_max_m} m (pitch_deg {preset.pitch_deg}, roll_deg {preset.roll_deg})")


@dataclass
class Room:
    """Axis-aligned room: floor [x_min, x_max] x [y_min, y_max] (m), ceiling at ``height_m``.
    ``walls`` names the walls present among back (y = y_max), left (x = x_min), right (x = x_max);
    where a side wall is missing the floor and ceiling run on to ``open_extent_m``."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    height_m: float
    walls: tuple[str, ...]
    open_extent_m: float = 12.0

    def floor_bounds(self) -> tuple[float, float]:
        """x range (m) of the floor: the room where walls stand, further where they do not."""
        x0 = self.x_min if "left" in self.walls else -self.open_extent_m
        x1 = self.x_max if "right" in self.walls else self.open_extent_m
        return x0, x1

    def surfaces(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(name, vertices (4, 3) m world, triangles (2, 3)) of floor, ceiling and walls."""
        x0, x1 = self.floor_bounds()
        y0, y1, hz = self.y_min, self.y_max, self.height_m
        quad = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
        out = [
            ("floor", np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float), quad),
            ("ceiling", np.array([[x0, y0, hz], [x1, y0, hz], [x1, y1, hz], [x0, y1, hz]], float), quad),
            ("back", np.array([[x0, y1, 0], [x1, y1, 0], [x1, y1, hz], [x0, y1, hz]], float), quad),
        ]
        for name, x in (("left", x0), ("right", x1)):
            if name in self.walls:
                out.append((name, np.array([[x, y0, 0], [x, y1, 0], [x, y1, hz], [x, y0, hz]], float), quad))
        return out

    def wall_lines(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(point on wall (2,), inward unit normal (2,)) of each wall, floor plane."""
        lines = [(np.array([0.0, self.y_max]), np.array([0.0, -1.0]))]
        if "left" in self.walls:
            lines.append((np.array([self.x_min, 0.0]), np.array([1.0, 0.0])))
        if "right" in self.walls:
            lines.append((np.array([self.x_max, 0.0]), np.array([-1.0, 0.0])))
        return lines


@dataclass
class PlacedObject:
    """An object in the world: footprint centre ``base_w`` (3,) m at its base height, ``yaw_rad``
    about world Z (object u axis = (cos, sin, 0)). ``support`` is the index of the object it
    stands on (None = floor); ``mode`` the placement mode that put it there; ``annotated`` False
    for clutter (rendered, never annotated)."""

    spec: CategorySpec
    mesh: ObjectMesh
    base_w: np.ndarray
    yaw_rad: float
    mode: str
    support: int | None = None
    support_surface: int | None = None
    annotated: bool = True

    def axes_world(self) -> np.ndarray:
        """(3, 3) object axes u, v, z in world (columns)."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def vertices_world(self) -> np.ndarray:
        """(N, 3) m."""
        return self.mesh.vertices @ self.axes_world().T + self.base_w

    def box_world(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """GT box in world: centre (3,) m, dimensions (W, H, L) m, R (3, 3) local axes (columns).

        Local x = object u (spans L), local y = down (spans H), local z = object v (spans W).
        """
        A = self.axes_world()
        su, sv, sz = self.mesh.size_uvz
        R = np.stack([A[:, 0], -UP, A[:, 1]], -1)
        return self.base_w + np.array([0.0, 0.0, sz / 2]), np.array([sv, sz, su]), R

    def footprint(self, margin: float = 0.0) -> np.ndarray:
        """(4, 2) world floor-plane corners of the footprint grown by ``margin`` (m) on each side."""
        hu, hv = self.mesh.size_uvz[0] / 2 + margin, self.mesh.size_uvz[1] / 2 + margin
        local = np.array([[-hu, -hv], [hu, -hv], [hu, hv], [-hu, hv]])
        A = self.axes_world()[:2, :2]
        return local @ A.T + self.base_w[:2]


@dataclass
class Scene:
    """Camera, room and objects of one scene; ``attempted`` counts objects the layout tried,
    ``failed`` lists (category, mode) of those it found no spot for."""

    camera: Camera
    room: Room
    objects: list[PlacedObject] = field(default_factory=list)
    attempted: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)


def projected_box(obj: PlacedObject, cam: Camera) -> np.ndarray | None:
    """XYXY px (4,) of the projected GT box corners, unclipped; None if a corner is not > NEAR_M
    in front of the camera."""
    c, d, R = obj.box_world()
    corners = cam.to_cam(box_corners(c, d, R))
    if corners[:, 2].min() <= NEAR_M:
        return None
    uv = cam.project(corners)
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def clip_box(xyxy: np.ndarray, width: int, height: int) -> np.ndarray:
    """XYXY px clipped to the image's pixel area [-0.5, W - 0.5] x [-0.5, H - 0.5]."""
    lo, hi = np.array([-0.5, -0.5]), np.array([width - 0.5, height - 0.5])
    return np.concatenate([np.clip(xyxy[:2], lo, hi), np.clip(xyxy[2:], lo, hi)])


def box_area(xyxy: np.ndarray) -> float:
    return float(max(xyxy[2] - xyxy[0], 0.0) * max(xyxy[3] - xyxy[1], 0.0))


def truncation_of(proj_xyxy: np.ndarray, width: int, height: int) -> float:
    """Share of a projected box's area outside the image, in [0, 1]."""
    area = box_area(proj_xyxy)
    if area <= 0:
        return 1.0
    return float(min(max(1.0 - box_area(clip_box(proj_xyxy, width, height)) / area, 0.0), 1.0))


def rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quads (4, 2) given in order; touching counts as overlap."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            n = np.array([-edge[1], edge[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _horizontal_dir(cam: Camera, col: float) -> np.ndarray:
    """Unit floor-plane direction (2,) of the ray through column ``col`` at the principal row."""
    d = cam.ray_dirs_world(np.array(col), np.array(cam.K[1, 2]))
    h = d[:2]
    return h / np.linalg.norm(h)


def _ground_distance(cam: Camera, col: float, row: float) -> float:
    """Floor-plane distance (m) from the camera to where the ray through (col, row) meets the floor
    (inf when it does not)."""
    d = cam.ray_dirs_world(np.array(col), np.array(row))
    if d[2] >= -1e-6:
        return float("inf")
    t = cam.C_w[2] / -d[2]
    return float(np.linalg.norm(d[:2] * t))


def _fits(
    obj: PlacedObject, scene: Scene, others: list[PlacedObject], other_boxes: list[np.ndarray],
    preset: SynthPreset,
) -> bool:
    """Inside the room, clear of ``others``, fully in front of the camera, and doing what its mode
    promises: ``edge`` objects are truncated, the others are not; ``free`` objects lie fully in
    view and clear of the others' image boxes; ``behind`` ones overlap another's image box.
    ``other_boxes`` are the others' projected boxes clipped to the image (XYXY px)."""
    fp = obj.footprint(FOOTPRINT_MARGIN_M / 2)
    room = scene.room
    x0, x1 = room.floor_bounds()
    m = FOOTPRINT_MARGIN_M / 2
    if fp[:, 0].min() < x0 + m or fp[:, 0].max() > x1 - m or fp[:, 1].min() < room.y_min + m:
        return False
    if fp[:, 1].max() > room.y_max - m:
        return False
    if obj.base_w[2] + obj.mesh.size_uvz[2] > room.height_m - 0.05:
        return False
    for o in others:
        if rects_overlap(fp, o.footprint(FOOTPRINT_MARGIN_M / 2)):
            return False
    cam = scene.camera
    # The camera (someone holding it) stands on free floor, not over or inside the object.
    rel = (cam.C_w[:2] - obj.base_w[:2]) @ obj.axes_world()[:2, :2]
    if np.all(np.abs(rel) < obj.mesh.size_uvz[:2] / 2 + CAMERA_CLEARANCE_M):
        return False
    proj = projected_box(obj, cam)
    if proj is None:
        return False
    truncation = truncation_of(proj, cam.width, cam.height)
    if obj.mode == "edge":
        return truncation > preset.truncated_above
    if truncation > (0.0 if obj.mode == "free" else preset.truncated_above):
        return False
    if obj.mode == "wall":
        return True
    area = box_area(proj)
    overlaps = []
    for other in other_boxes:
        inter = np.concatenate([np.maximum(proj[:2], other[:2]), np.minimum(proj[2:], other[2:])])
        overlaps.append(box_area(inter) / max(min(area, box_area(other)), 1e-9))
    if obj.mode == "free":
        return max(overlaps, default=0.0) <= FREE_MAX_OVERLAP
    return max(overlaps, default=0.0) >= BEHIND_MIN_OVERLAP  # behind


def _propose_floor(
    spec: CategorySpec, mesh: ObjectMesh, scene: Scene, rng: Rng, mode: str, floor_objs: list[PlacedObject]
) -> PlacedObject | None:
    """One random placement of ``mesh`` in ``mode`` (not yet checked)."""
    cam = scene.camera
    W, H = cam.width, cam.height
    r_bottom = _ground_distance(cam, cam.K[0, 2], H - 1)
    if not np.isfinite(r_bottom) or r_bottom <= 0:
        return None  # the image's bottom row misses the floor (a camera tilted up): nowhere to stand
    r_lo = max(0.8, 0.85 * r_bottom)
    r_hi = max(r_lo + 0.5, min(7.5, scene.room.y_max - 0.3))
    yaw = float(rng.uniform(0, 2 * np.pi))
    C = cam.C_w[:2]
    if mode == "free":
        # Near enough objects would not fit in the image: start where the footprint clears the
        # bottom edge and the top clears the upper edge.
        half = 0.5 * float(np.linalg.norm(mesh.size_uvz[:2]))
        up = np.arctan2(cam.K[1, 2] + 0.5, cam.K[1, 1]) - np.deg2rad(cam.pitch_deg)  # top ray elevation
        rise = mesh.size_uvz[2] - cam.C_w[2]
        r_fit = r_bottom + half
        if rise > 0:
            r_fit = max(r_fit, rise / np.tan(up) + half if up > 0.01 else np.inf)
        r_free = max(r_lo, r_fit)
        if r_free >= r_hi:
            return None
        p = C + rng.uniform(r_free, r_hi) * _horizontal_dir(cam, rng.uniform(0.05, 0.95) * W)
    elif mode == "edge":
        if rng.random() < 0.7:
            col = rng.uniform(-0.08, 0.08) * W + (0 if rng.random() < 0.5 else W - 1)
            p = C + rng.uniform(r_lo, r_hi) * _horizontal_dir(cam, col)
        else:
            p = C + rng.uniform(0.7, 1.05) * r_bottom * _horizontal_dir(cam, rng.uniform(0.1, 0.9) * W)
    elif mode == "behind":
        front = floor_objs[int(rng.integers(len(floor_objs)))]
        fc = front.base_w[:2]
        d = (fc - C) / max(np.linalg.norm(fc - C), 1e-6)
        perp = np.array([-d[1], d[0]])
        reach = 0.5 * (np.linalg.norm(front.mesh.size_uvz[:2]) + np.linalg.norm(mesh.size_uvz[:2]))
        p = fc + d * (reach + rng.uniform(0.05, 0.7)) + perp * rng.uniform(-0.5, 0.5) * max(
            front.mesh.size_uvz[:2]
        )
    elif mode == "wall":
        lines = scene.room.wall_lines()
        q, n = lines[int(rng.integers(len(lines)))]
        h = _horizontal_dir(cam, rng.uniform(0.0, 1.0) * W)
        denom = float(h @ n)
        if denom >= -1e-3:  # the viewing ray runs away from or along this wall
            return None
        t = float((q - C) @ n) / denom
        hit = C + t * h
        p = hit + n * (mesh.size_uvz[1] / 2 + FOOTPRINT_MARGIN_M)
        yaw = float(np.arctan2(-n[0], n[1]))  # object +v (its front) along the inward normal
    else:
        raise ValueError(mode)
    return PlacedObject(spec, mesh, np.array([p[0], p[1], 0.0]), yaw, mode)


def _place_stacked(
    spec: CategorySpec, mesh: ObjectMesh, scene: Scene, rng: Rng
) -> PlacedObject | None:
    """Put a small object on a free support surface of a floor object, or return None."""
    options = [
        (j, k)
        for j, o in enumerate(scene.objects)
        if o.support is None and o.spec.name in spec.on
        for k, s in enumerate(o.mesh.supports)
        if s.clearance_m > mesh.size_uvz[2] + 0.02
    ]
    if not options:
        return None
    for _ in range(TRIES_PER_OBJECT):
        j, k = options[int(rng.integers(len(options)))]
        host = scene.objects[j]
        s = host.mesh.supports[k]
        u0, u1, v0, v1 = s.rect_uv
        local = np.array([rng.uniform(u0, u1), rng.uniform(v0, v1)])
        A = host.axes_world()
        base = host.base_w + A[:, :2] @ local + np.array([0.0, 0.0, s.z_m])
        cand = PlacedObject(spec, mesh, base, float(rng.uniform(0, 2 * np.pi)), "stacked", j, k)
        fp_local = (cand.footprint(0.01) - host.base_w[:2]) @ A[:2, :2]  # into host (u, v)
        if fp_local[:, 0].min() < u0 or fp_local[:, 0].max() > u1:
            continue
        if fp_local[:, 1].min() < v0 or fp_local[:, 1].max() > v1:
            continue
        mates = [o for o in scene.objects if o.support == j and o.support_surface == k]
        if not _fits_stacked(cand, scene, mates):
            continue
        return cand
    return None


def _fits_stacked(obj: PlacedObject, scene: Scene, mates: list[PlacedObject]) -> bool:
    if obj.base_w[2] + obj.mesh.size_uvz[2] > scene.room.height_m - 0.05:
        return False
    for o in mates:
        if rects_overlap(obj.footprint(0.01), o.footprint(0.01)):
            return False
    return projected_box(obj, scene.camera) is not None


def sample_scene(
    rng: Rng, preset: SynthPreset, width: int, height: int, p_edge: float, p_behind: float
) -> Scene:
    """A random scene: camera, room, floor objects by placement mode, then stacked small objects.

    ``p_edge`` / ``p_behind`` are the probabilities of the edge / behind placement modes (the
    writer may steer them away from the preset's values towards its target shares).
    """
    cam = sample_camera(rng, preset, width, height)
    floor_specs = [c for c in CATEGORIES if c.on_floor]
    stack_specs = [c for c in CATEGORIES if c.stackable]
    n_floor = int(rng.integers(preset.n_floor[0], preset.n_floor[1] + 1))
    n_stack = int(rng.integers(preset.n_stacked[0], preset.n_stacked[1] + 1))
    floor_meshes = []
    for _ in range(n_floor):
        spec = floor_specs[int(rng.integers(len(floor_specs)))]
        floor_meshes.append((spec, build_object(spec, draw_size(spec, rng, preset.size_factor), rng)))
    # Stacked objects need a host: make at least one table likely when any are requested.
    if n_stack and not any(s.name in ("table", "cabinet", "shelf") for s, _ in floor_meshes) and floor_meshes:
        spec = CATEGORY_BY_NAME["table"]
        floor_meshes[-1] = (spec, build_object(spec, draw_size(spec, rng, preset.size_factor), rng))
    tallest = max((m.size_uvz[2] for _, m in floor_meshes), default=1.0)
    largest = max((max(m.size_uvz[:2]) for _, m in floor_meshes), default=1.0)
    room = Room(
        x_min=-max(rng.uniform(2.2, 4.5), 0.6 * largest + 0.5),
        x_max=max(rng.uniform(2.2, 4.5), 0.6 * largest + 0.5),
        y_min=-1.0,
        y_max=max(rng.uniform(4.5, 8.5), 1.2 * largest + 2.0),
        height_m=max(rng.uniform(2.6, 3.0), tallest + 0.6),
        walls=("back", "left", "right") if rng.random() < 0.6 else (("back", "left"), ("back", "right"))[
            int(rng.integers(2))],
    )
    scene = Scene(cam, room)
    # Large objects first: they are the hardest to fit, and small ones fill the gaps.
    floor_meshes.sort(key=lambda sm: -float(sm[1].size_uvz[0] * sm[1].size_uvz[1]))
    placed: list[PlacedObject] = []
    placed_boxes: list[np.ndarray] = []
    for spec, mesh in floor_meshes:
        scene.attempted += 1
        # The mode is drawn once per object, not per try: retries would otherwise favour the modes
        # whose constraints are easiest to meet and skew the shares.
        r = rng.random(3)
        if spec.wall and r[0] < preset.p_wall:
            mode = "wall"
        elif placed and r[1] < p_behind:
            mode = "behind"
        elif r[2] < p_edge:
            mode = "edge"
        else:
            mode = "free"
        cand = None
        for m in (mode, *FALLBACK_MODES[mode]):
            if (m == "wall" and not spec.wall) or (m == "behind" and not placed):
                continue
            for _ in range(TRIES_PER_OBJECT):
                cand = _propose_floor(spec, mesh, scene, rng, m, placed)
                if cand is not None and _fits(cand, scene, placed, placed_boxes, preset):
                    break
                cand = None
            if cand is not None:
                break
        if cand is None:
            scene.failed.append((spec.name, mode))
            continue
        scene.objects.append(cand)
        placed.append(cand)
        proj = projected_box(cand, cam)
        assert proj is not None  # _fits checked it
        placed_boxes.append(clip_box(proj, cam.width, cam.height))
    for _ in range(n_stack):
        scene.attempted += 1
        hosts = {o.spec.name for o in placed if o.mesh.supports}
        usable = [c for c in stack_specs if hosts.intersection(c.on)]
        cand = None
        # A fresh category and size per round: a monitor may find no table, a box be too big.
        for _ in range(STACK_ROUNDS if usable else 0):
            spec = usable[int(rng.integers(len(usable)))]
            size = draw_size(spec, rng, preset.size_factor) * np.array([*(2 * [spec.stacked_scale]), 1.0])
            cand = _place_stacked(spec, build_object(spec, size, rng), scene, rng)
            if cand is not None:
                break
        if cand is None:
            scene.failed.append(("any", "stacked"))
        else:
            scene.objects.append(cand)
    return scene
