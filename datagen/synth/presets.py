"""Settings of the synthetic generator: camera, layout, sizes and sensor noise.

Two presets exist: ``default`` (varied scenes for tests and demos) and ``eval`` (a pinned
benchmark setting; its values are listed in the package docstring of :mod:`datagen.synth`).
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


@dataclass(frozen=True)
class LidarNoise:
    """LiDAR-like sparse depth: ``n_lines`` (min, max) scan lines (image rows), evenly spaced over
    the image height, every ``col_step``-th column on each line; Gaussian range noise of std
    ``sigma_m + sigma_rel * z`` (m); random ``dropout`` per return; no return beyond
    ``max_range_m``. Every other pixel is 0."""

    n_lines: tuple[int, int] = (32, 64)
    col_step: int = 2
    sigma_m: float = 0.01
    sigma_rel: float = 0.001
    dropout: float = 0.05
    max_range_m: float = 60.0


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
    fx = fy = ``focal_ratio`` x width; principal point = image centre + ``principal_jitter`` x
    size. Objects with fewer than ``min_visible_px`` visible pixels are not annotated. An object
    counts as occluded when visibility < ``occluded_below_visibility`` and truncated when
    truncation > ``truncated_above``; ``target_share_*`` (None = no target) steer the placement
    modes so that the measured shares approach them.
    """

    name: str = "default"
    n_floor: tuple[int, int] = (4, 9)
    n_stacked: tuple[int, int] = (0, 4)
    size_factor: tuple[float, float] | None = None
    p_edge: float = 0.15
    p_behind: float = 0.25
    p_wall: float = 0.3
    camera_height_m: tuple[float, float] = (1.0, 1.8)
    pitch_deg: tuple[float, float] = (5.0, 30.0)
    roll_deg: float = 5.0
    yaw_deg: float = 20.0
    focal_ratio: tuple[float, float] = (0.8, 1.2)
    principal_jitter: float = 0.02
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    lidar: LidarNoise = field(default_factory=LidarNoise)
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

PRESETS: dict[str, SynthPreset] = {p.name: p for p in (DEFAULT_PRESET, EVAL_PRESET)}


def get_preset(preset: str | SynthPreset | None) -> SynthPreset:
    """Resolve a preset name (None = ``default``) or pass a SynthPreset through."""
    if isinstance(preset, SynthPreset):
        return preset
    name = preset or "default"
    if name not in PRESETS:
        raise ValueError(f"unknown synth preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]
