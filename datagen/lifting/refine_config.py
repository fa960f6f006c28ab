"""Configuration of the translation and rotation refinement of lifted 3D boxes.

Defaults are the WildDet3D-Data paper's numbers where it gives them; fields marked "(ours)" are
choices the paper leaves open. Every field has a ``description`` because the workspace writer
emits it as a comment in ``datagen.toml``; keep them short and self-contained.
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field, model_validator

from datagen.config import Section, check_budget

# The coarse grid's 3D terms are (steps^3, points) arrays: 25^3 centres x 256 points is 32 MB each.
GRID_STEPS_MAX = 25
GRID_BUDGET = 25**3 * 256


class TranslateConfig(Section):
    """Centre-only refinement: coarse grid, L-BFGS-B, adaptive switch to height scaling."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    # --- loss L = L3D + w_2d * L2D, L3D = w_in * L_in + w_tight * L_tight
    w_in: float = Field(1.0, ge=0.0, description="weight of the inclusion term L_in inside L3D")
    w_tight: float = Field(0.5, ge=0.0, description="weight of the tightness term L_tight inside L3D")
    w_2d: float = Field(0.5, ge=0.0, description="weight of L2D = 1 - GIoU(projected box, 2D box) in the loss")
    inclusion_buffer_m: float = Field(
        0.02, ge=0.0, description="metres an anchor may lie outside the box before L_in counts it"
    )
    tightness_buffer_m: float = Field(
        0.1, ge=0.0, description="metres a visible face may lie from the point cloud before L_tight counts it"
    )
    tightness: Literal["faces_to_cloud", "points_to_faces"] = Field(
        "faces_to_cloud",
        description="(our reading) faces_to_cloud: each visible face's gap to the cloud's extreme towards it; "
        "points_to_faces: each point's distance to the nearest visible face (pulls boxes onto inner surfaces)",
    )
    tightness_quantile: float = Field(
        0.02, ge=0.0, lt=0.5, description="(ours) faces_to_cloud: the cloud's extremes are these quantiles per axis"
    )
    robust_scale_rel: float = Field(
        0.1,
        gt=0.0,
        description="(ours) scale tau of the robust penalty e^2/(e^2+tau^2), as a share of the box half-diagonal",
    )
    max_loss_points: int = Field(
        256, ge=1, le=4096, description="(ours) points used by L_tight, an evenly strided subset when there are more"
    )
    max_loss_anchors: int = Field(
        256, ge=1, le=4096, description="(ours) anchors used by L_in, an evenly strided subset when there are more"
    )
    clip_to_image: bool = Field(
        True, description="(ours) compare the 2D box with the projected box clipped to the image"
    )

    # --- coarse grid and L-BFGS-B
    grid_steps: int = Field(
        5, ge=1, le=GRID_STEPS_MAX,
        description="grid points per box axis (5^3 = 125 centres); its loss arrays hold steps^3 x "
        f"max(max_loss_points, max_loss_anchors) values, at most {GRID_BUDGET:,}",
    )
    grid_scale: float = Field(
        1.0, ge=0.0, description="grid window: +-grid_scale * extent / 2 about the start along each box axis"
    )
    max_iter: int = Field(100, ge=0, le=10_000, description="L-BFGS-B iteration limit; 0 keeps the best grid point")
    ftol: float = Field(1e-6, gt=0.0, description="L-BFGS-B relative loss-change tolerance")
    xtol_rel: float = Field(
        1e-3, ge=0.0, description="(ours) stop L-BFGS-B after 2 iterations moving < this share of each half-extent"
    )
    max_line_search: int = Field(
        5, ge=1, le=100,
        description="(ours) L-BFGS-B line-search steps per iteration; IoU kinks make long searches futile"
    )
    fd_step_rel: float = Field(
        1e-3, gt=0.0, le=1.0,
        description="(ours) central-difference step of the gradient, as a share of each half-extent"
    )

    min_improvement: float = Field(
        0.06, ge=0.0,
        description="(ours) keep the input centre unless the optimum lowers the loss by at least this (loss units); "
        "smaller gains are the loss's own bias (docs/decisions.md)",
    )

    # --- adaptive switch to height-based scaling
    adaptive_switch: bool = Field(True, description="fall back to height scaling when the optimised box fits badly")
    switch_iou: float = Field(
        0.4,
        ge=0.0,
        le=1.0,
        description="(our reading) use height scaling when the optimised box's projected 2D IoU is below this",
    )
    height_weight: float = Field(
        0.7, ge=0.0, le=1.0, description="weight of the height ratio in the size ratio (width gets 1 - this)"
    )
    height_scale_iters: int = Field(
        3, ge=1, le=100, description="(ours) fixed-point passes of height scaling (perspective makes one pass inexact)"
    )

    # --- percentile depth scaling
    percentile_scaling: bool = Field(
        True, description="(ours) move the start along its ray when its depth disagrees with the points"
    )
    depth_percentile: float = Field(
        50.0, ge=0.0, le=100.0, description="(ours) percentile of depths compared between points and box surface"
    )
    depth_ratio_threshold: float = Field(
        1.2, ge=1.0, description="(ours) rescale when max(z_points/z_box, z_box/z_points) exceeds this"
    )
    min_percentile_rays: int = Field(
        10, ge=1, description="(ours) point rays that must hit the box; fewer -> use the centre ray's entry depth"
    )
    near_m: float = Field(0.05, gt=0.0, description="near plane (m) for projecting boxes")

    @model_validator(mode="after")
    def _grid_fits(self) -> TranslateConfig:
        check_budget(("grid_steps", "max_loss_points", "max_loss_anchors"),
                     "grid_steps^3 x max(max_loss_points, max_loss_anchors)",
                     self.grid_steps ** 3 * max(self.max_loss_points, self.max_loss_anchors), GRID_BUDGET,
                     "the grid's loss arrays would not fit in memory")
        return self


class RotateConfig(Section):
    """Gravity alignment, then a yaw search about gravity kept only when it lowers the loss."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    gravity_align: bool = Field(
        True, description="make the box axis closest to gravity the H axis, exactly parallel to it"
    )
    yaw_refine: bool = Field(True, description="search yaw offsets about gravity after the alignment")
    yaw_range_deg: float = Field(15.0, ge=0.0, le=90.0, description="(ours) yaw offsets searched: +-this, degrees")
    yaw_step_deg: float = Field(
        2.5, ge=0.05, le=90.0, description="(ours) step of the coarse yaw grid, degrees (at least 0.05: at most "
        "3,601 offsets)",
    )
    yaw_fine_steps: int = Field(
        5, ge=0, le=100,
        description="(ours) offsets of a second grid spanning +-one coarse step around the best; 0 = none"
    )
    min_improvement: float = Field(
        0.06,
        ge=0.0,
        description="(ours) loss decrease (loss units) a yaw change must bring to be kept; smaller gains turn good "
        "yaws into worse ones (docs/decisions.md)",
    )
    retranslate: Literal["none", "lbfgs"] = Field(
        "lbfgs", description="(ours) re-optimise the centre (L-BFGS-B, no grid) at the chosen yaw"
    )
    retranslate_max_iter: int = Field(
        20, ge=0, le=10_000,
        description="(ours) L-BFGS-B iterations of that re-optimisation (5 left a 9 cm error in tests)"
    )
