"""Config of the ``mesh_complete`` generator (:mod:`datagen.lifting.mesh_complete`).

Every value is ours (the WildDet3D-Data paper has no such generator), tuned on
``datagen synth --preset eval`` scenes.
"""

from __future__ import annotations

from pydantic import Field

from datagen.config import Section


class MeshCompleteConfig(Section):
    """Visible points completed by mirror symmetry (and down to their support), hull, upright box."""

    max_points: int = Field(600, gt=0, description="object points mirrored and scored (random subsample)")
    search_points: int = Field(200, gt=0, description="points mirrored while the planes are scored (subsample)")
    background_quantile: float = Field(
        0.9, ge=0.0, le=1.0, description="a surface outside the object's mask farther than this depth quantile of "
        "its points (plus the tolerance) is background: the object cannot extend behind it")
    yaw_steps: int = Field(36, ge=4, description="mirror-plane normals searched over [0, 360 deg)")
    offset_steps: int = Field(16, ge=2, description="mirror-plane offsets per normal")
    refine_deg: float = Field(5.0, ge=0.0, description="the best plane is refined within this yaw (deg) and one "
                              "offset step either side")
    max_extension: float = Field(
        1.0, ge=0.0,
        description="mirror planes lie between the points' median and their far side plus this share of the "
        "footprint's diagonal along the normal",
    )
    tol_m: float = Field(0.03, gt=0.0, description="depth tolerance (m): a point within it of the measured depth "
                         "lies on the observed surface")
    tol_rel: float = Field(0.01, ge=0.0, description="plus this share of the point's depth")
    claim_dilate_px: int = Field(2, ge=0, description="the object's mask grown by this (px) is where it may be seen")
    w_violation: float = Field(4.0, ge=0.0, description="score weight of mirrored points seen where the object is "
                               "not (in front of the measured surface, or on a surface outside its mask / box)")
    max_violation: float = Field(0.05, ge=0.0, le=1.0, description="a plane whose mirrored points are seen where "
                                 "the object is not more often than this share is refused")
    w_hidden: float = Field(0.0, ge=0.0, description="score weight of mirrored points hidden behind a measured "
                            "surface (plausible, unseen) against points landing on the object's own surface (1)")
    w_occluded: float = Field(0.5, ge=0.0, description="score weight of mirrored points hidden behind another "
                              "surface (an occluder): unseen, so no evidence either way")
    min_score: float = Field(0.6, description="no mirror plane scoring at least this: the visible points alone")
    second_plane: bool = Field(True, description="also search the mirror plane at right angles to the best one")
    yaw_from_plane: bool = Field(True, description="the box's footprint axes follow the mirror plane (when one "
                                 "was used) instead of the least-area search")
    yaw_window_deg: float = Field(8.0, ge=0.0, description="... within this many degrees of the plane's (least "
                                  "area there)")
    support: bool = Field(True, description="extend the completed points down to the floor while the space "
                          "below them is hidden from the camera")
    support_steps: int = Field(24, ge=2, description="levels tested between the bottom and the floor")
    support_first_m: float = Field(0.02, ge=0.0, description="the first level tested lies this far (m) below "
                                   "the bottom")
    support_gap_m: float = Field(0.15, ge=0.0, description="a level's point hidden behind a surface within this "
                                 "horizontal distance (m) of it is taken as seen: the surface it would stand on")
    support_max_violation: float = Field(0.25, ge=0.0, le=1.0, description="a level with more than this share "
                                         "of its points seen where the object is not ends the extension")
    boundary_compensation: bool = Field(
        True, description="widen the footprint and raise the top by the outline the points lost (mask erosion, "
        "the box path's dropped edge cells), converted to metres at the object's depth (as ransac_pca)")
    frustum_growth: bool = Field(True, description="grow the box's hidden far sides until its projection fills "
                                 "the 2D box (ransac_pca's step 4, with its settings)")
    hull_quantile: float = Field(0.0, ge=0.0, lt=0.5, description="points beyond these quantiles (and 1 - it) "
                                 "along gravity and the footprint's principal axes are left out of the hull")
