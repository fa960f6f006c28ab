"""Settings of the synthetic generator: camera, layout, sizes and sensor noise.

Three presets exist: ``default`` (varied indoor scenes for tests and demos), ``eval`` (a pinned
indoor benchmark setting) and ``lidar`` (KITTI-like street scenes seen by a camera and a spinning
64-beam LiDAR whose returns are projected into the image); their values and the measured scene
statistics are listed in the package docstring of :mod:`datagen.synth`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class DepthNoise:
    """Kinect-like dense depth noise (Nguyen et al. 2012 axial model plus dropouts and edge artefacts).

    Axial std (m) at depth z (m): ``sigma0_m + sigma_quad_m_per_m2 * (z - sigma_z0_m)**2``.
    A pixel drops out (0 = no measurement) with probability ``dropout`` plus, when the angle
    between the surface normal and the ray exceeds ``grazing_start_deg``, up to
    ``grazing_dropout`` more, growing linearly to 90°. ``hole_blobs`` (min, max) round holes per
    image with radius ``hole_radius_frac`` (min, max) x image width. At depth edges (neighbour
    differs by more than ``edge_threshold_m``) a pixel becomes a flying pixel (a random mix of
    the two depths) with probability ``flying_prob``. Depths outside
    [``min_range_m``, ``max_range_m``] are not measured.

    Structured-light effects (all off at their defaults; the ``indoor`` preset turns them on):
    ``shadow_baseline_m`` > 0: the projector sits that far left of the camera (Kinect v1: 7.5 cm),
    so the background just right of a nearer surface, where the projector's pattern is blocked, has
    no depth (a pixel at depth z is shadowed when the pixel k columns to its left is nearer than
    z f b / (f b + k z), f the focal length in px); ``edge_hole_prob``: a pixel on a depth step
    drops out with this probability (before the flying-pixel draw); dark surfaces drop out with
    probability ``dark_dropout`` x (1 - albedo / ``dark_albedo``) below mean albedo ``dark_albedo``;
    specular ones (mirrors, screens) with ``specular_dropout``; beyond ``far_dropout_start_m`` the
    dropout grows linearly to ``far_dropout`` at ``max_range_m``.
    """

    sigma0_m: float = 0.0012
    sigma_quad_m_per_m2: float = 0.0019
    sigma_z0_m: float = 0.4
    dropout: float = 0.01
    grazing_dropout: float = 0.4
    grazing_start_deg: float = 70.0
    hole_blobs: tuple[int, int] = (1, 5)
    hole_radius_frac: tuple[float, float] = (0.005, 0.025)
    flying_prob: float = 0.5
    edge_threshold_m: float = 0.08
    min_range_m: float = 0.4
    max_range_m: float = 8.0
    shadow_baseline_m: float = 0.0
    edge_hole_prob: float = 0.0
    dark_albedo: float = 0.0
    dark_dropout: float = 0.0
    specular_dropout: float = 0.0
    far_dropout_start_m: float | None = None
    far_dropout: float = 0.0


@dataclass(frozen=True)
class LidarNoise:
    """Row-pattern sparse depth (the indoor presets' ``--sparse-depth``, kept for their figures; a
    real scan pattern is :class:`SpinningLidar`): ``n_lines`` (min, max) scan lines (image rows),
    evenly spaced over the image height, every ``col_step``-th column on each line; Gaussian range noise of std
    ``sigma_m + sigma_rel * z`` (m); random ``dropout`` per return; no return beyond
    ``max_range_m``. Every other pixel is 0."""

    n_lines: tuple[int, int] = (32, 64)
    col_step: int = 2
    sigma_m: float = 0.01
    sigma_rel: float = 0.001
    dropout: float = 0.05
    max_range_m: float = 60.0


@dataclass(frozen=True)
class SpinningLidar:
    """A spinning multi-beam LiDAR (Velodyne HDL-64E-like) rigidly mounted beside the camera, its
    returns projected into the image as KITTI's velodyne depth maps are.

    Beams: ``beam_blocks`` lists (count, elevation of the first beam deg, spacing deg) per block,
    elevations measured from the camera's horizontal plane (the x-z plane; up positive), so the
    default is 32 beams from +2° down in 1/3° steps and 32 from -8.83° down in 1/2° steps (64 in
    all, ~0.42° apart on average). Azimuth: one firing every ``azimuth_step_deg`` (0.17° for a 10 Hz
    spin) with a random phase per frame, over the camera's horizontal field of view. Origin:
    ``origin_cam_m`` (x, y, z) in the camera frame (KITTI: 8 cm above and 27 cm behind the camera).
    A beam returns from the first surface it hits within ``max_range_m`` when the surface's
    reflectivity (its mean albedo) x |cos incidence|^``cos_power`` reaches ``reflect_min`` x
    (range / ``ref_range_m``)^2 x a log-normal factor of std ``reflect_jitter`` (dark and grazing
    surfaces drop out, more so far away); glass returns with probability ``glass_return``; any
    return drops with probability ``dropout``. Range noise: Gaussian, std ``sigma_m``. The return
    point is projected with K to the nearest pixel; where several land on one pixel the nearest
    depth is kept. Every other pixel is 0.
    """

    beam_blocks: tuple[tuple[int, float, float], ...] = ((32, 2.0, 1.0 / 3.0), (32, -8.83, 0.5))
    azimuth_step_deg: float = 0.17
    origin_cam_m: tuple[float, float, float] = (0.0, -0.08, -0.27)
    max_range_m: float = 120.0
    reflect_min: float = 0.015
    ref_range_m: float = 50.0
    cos_power: float = 0.5
    reflect_jitter: float = 0.3
    glass_return: float = 0.15
    dropout: float = 0.01
    sigma_m: float = 0.02

    def elevations_deg(self) -> list[float]:
        """The beams' elevation angles (deg, up positive, from the camera's x-z plane), top first."""
        return [top - k * step for n, top, step in self.beam_blocks for k in range(n)]


@dataclass(frozen=True)
class StreetLayout:
    """A KITTI-like street: a straight road along world +Y with ``lanes`` (min, max) lanes of
    ``lane_width_m``, the camera in one of the right-hand lanes, parking strips (``p_parking`` per
    side, ``parking_width_m`` wide), sidewalks ``sidewalk_m`` wide, then building blocks set back
    ``setback_m`` with heights ``building_height_m`` and gaps (probability ``p_gap`` per block), a
    cross street's block ahead with probability ``p_cross_street`` at ``cross_street_m``, poles and
    trees (``n_clutter``; not annotated) on the sidewalks.

    Objects per scene (min, max; uniform): ``n_car``, ``n_pedestrian``, ``n_cyclist``; a van and a
    truck with probabilities ``p_van`` and ``p_truck``. Vehicles stand in the lanes (driving, along
    the road, oncoming in the left half) or parked in the strips (``p_parked``), ``p_any_yaw`` of
    them at any yaw; pedestrians on the sidewalks or crossing (``p_crossing``); cyclists near the
    lane edges. Forward distance of an object's centre: ``vehicle_distance_m`` / ``vru_distance_m``
    (pedestrians and cyclists). Footprints keep ``margin_m`` apart.
    """

    lanes: tuple[int, int] = (2, 4)
    lane_width_m: float = 3.5
    p_parking: float = 0.6
    parking_width_m: float = 2.3
    sidewalk_m: tuple[float, float] = (2.0, 4.5)
    setback_m: tuple[float, float] = (0.0, 6.0)
    building_height_m: tuple[float, float] = (4.0, 18.0)
    building_length_m: tuple[float, float] = (8.0, 35.0)
    p_gap: float = 0.1
    p_cross_street: float = 0.5
    cross_street_m: tuple[float, float] = (45.0, 100.0)
    n_clutter: tuple[int, int] = (3, 10)
    n_car: tuple[int, int] = (1, 7)
    n_pedestrian: tuple[int, int] = (0, 3)
    n_cyclist: tuple[int, int] = (0, 1)
    p_van: float = 0.35
    p_truck: float = 0.15
    p_parked: float = 0.4
    p_any_yaw: float = 0.08
    p_crossing: float = 0.25
    vehicle_distance_m: tuple[float, float] = (5.0, 70.0)
    vru_distance_m: tuple[float, float] = (5.0, 45.0)
    margin_m: float = 0.4


@dataclass(frozen=True)
class SynthPreset:
    """Everything that shapes a synthetic data set apart from seed, scene count and resolution.

    Layout: ``n_floor`` / ``n_stacked`` (min, max) objects tried per scene on the floor and on
    other objects (an object is skipped when rejection sampling finds no free spot, so the
    rendered count can be lower). Each floor object is placed in one of the modes ``edge``
    (straddling an image border, so truncated), ``behind`` (behind an already placed object as
    seen from the camera, so partly occluded), ``wall`` (back against a wall, for furniture that
    has a back) or ``free`` (anywhere in view), with probabilities ``p_edge``, ``p_behind``,
    ``p_wall`` and the rest.
    Sizes: ``size_factor`` None draws each category's extents uniformly from its real-world
    ranges; (lo, hi) draws nominal size x a log-uniform factor in [lo, hi], per axis.
    Camera: height (m), pitch (° looking down), |roll| (°), |yaw| (° about the vertical) ranges;
    fx = fy = ``focal_ratio`` x width; principal point = image centre + (``principal_offset`` +
    ``principal_jitter`` x uniform(-1, 1)) x size. Objects with fewer than ``min_visible_px``
    visible pixels are not annotated. An object counts as occluded when visibility <
    ``occluded_below_visibility`` and truncated when truncation > ``truncated_above``;
    ``target_share_*`` (None = no target) steer the placement modes so that the measured shares
    approach them.
    ``scene``: "indoor" (a room with the 12 categories of :mod:`datagen.synth.shapes`, the fields
    above), "room" (a furnished room of :mod:`datagen.synth.rooms`: furniture built from parts,
    clutter; ``n_floor`` / ``n_stacked`` do not apply, the room type draws the pieces) or "street"
    (``street`` holds the layout; the placement modes, share targets and stacking do not apply).
    ``width`` / ``height``: the resolution used when the caller gives none. ``sparse_depth`` True:
    the preset always writes sparse depth. Sparse depth comes from ``spinning_lidar`` when set,
    else from the row pattern ``lidar`` (kept for the indoor presets' sparse figures).
    """

    name: str = "default"
    scene: str = "indoor"
    width: int = 640
    height: int = 480
    sparse_depth: bool = False
    n_floor: tuple[int, int] = (4, 9)
    n_stacked: tuple[int, int] = (0, 4)
    size_factor: tuple[float, float] | None = None
    p_edge: float = 0.15
    p_behind: float = 0.25
    p_wall: float = 0.3
    camera_height_m: tuple[float, float] = (1.0, 1.8)
    pitch_deg: tuple[float, float] = (5.0, 30.0)
    roll_deg: float = 5.0
    # A camera whose bottom image row meets the floor farther than this (m), or not at all, is drawn
    # again: it would see only walls and ceiling, and a photo in a detection dataset shows its objects
    # (set by camera_tilt_deg, whose upward pitches otherwise give object-less frames). None: no check.
    floor_view_max_m: float | None = None
    yaw_deg: float = 20.0
    focal_ratio: tuple[float, float] = (0.8, 1.2)
    principal_jitter: float = 0.02
    principal_offset: tuple[float, float] = (0.0, 0.0)
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    lidar: LidarNoise = field(default_factory=LidarNoise)
    spinning_lidar: SpinningLidar | None = None
    street: StreetLayout | None = None
    rgb_noise_std: float = 2.0
    min_visible_px: int = 50
    occluded_below_visibility: float = 0.9
    truncated_above: float = 0.05
    target_share_occluded: float | None = None
    target_share_truncated: float | None = None

    def to_dict(self) -> dict:
        """JSON-able form (tuples become lists)."""
        return dataclasses.asdict(self)


DEFAULT_PRESET = SynthPreset()

EVAL_PRESET = SynthPreset(
    name="eval",
    n_floor=(7, 7),
    n_stacked=(3, 3),
    size_factor=(0.5, 2.0),
    p_edge=0.2,
    p_behind=0.35,
    p_wall=0.25,
    target_share_occluded=0.3,
    target_share_truncated=0.2,
)

# KITTI-like: 1242 x 375 px, focal ~720 px, a camera 1.55-1.75 m above the road looking level.
LIDAR_PRESET = SynthPreset(
    name="lidar",
    scene="street",
    width=1242,
    height=375,
    sparse_depth=True,
    camera_height_m=(1.55, 1.75),
    pitch_deg=(-1.0, 1.5),
    roll_deg=1.0,
    yaw_deg=3.0,
    focal_ratio=(0.56, 0.60),
    principal_jitter=0.01,
    principal_offset=(-0.01, -0.04),  # KITTI: cx = 0.49 W, cy = 0.46 H
    spinning_lidar=SpinningLidar(),
    street=StreetLayout(),
)

# Real-shaped indoor rooms seen by a handheld Kinect-like RGB-D camera (the package docstring lists
# the values and the measured scene statistics).
INDOOR_PRESET = SynthPreset(
    name="indoor",
    scene="room",
    p_edge=0.2,
    p_behind=0.3,
    p_wall=0.5,
    camera_height_m=(1.0, 1.7),
    pitch_deg=(-5.0, 15.0),
    roll_deg=15.0,
    yaw_deg=25.0,
    focal_ratio=(0.78, 0.92),
    depth_noise=DepthNoise(
        min_range_m=0.5, max_range_m=8.0, flying_prob=0.2, edge_hole_prob=0.4, shadow_baseline_m=0.075,
        dark_albedo=0.12, dark_dropout=0.7, specular_dropout=0.9, far_dropout_start_m=6.0, far_dropout=0.4,
    ),
    target_share_occluded=0.35,
    target_share_truncated=0.25,
)

PRESETS: dict[str, SynthPreset] = {p.name: p for p in (DEFAULT_PRESET, EVAL_PRESET, LIDAR_PRESET, INDOOR_PRESET)}


def get_preset(preset: str | SynthPreset | None, sparse_depth: bool = False) -> SynthPreset:
    """Resolve a preset name or pass a SynthPreset through. None is ``default``, or ``lidar`` when
    ``sparse_depth`` asks for sparse depth (a real scan pattern needs the street scene)."""
    if isinstance(preset, SynthPreset):
        return preset
    name = preset or ("lidar" if sparse_depth else "default")
    if name not in PRESETS:
        raise ValueError(f"unknown synth preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]
