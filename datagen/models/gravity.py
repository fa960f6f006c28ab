"""Gravity backends without a model: ``dataset``, ``floor``, ``vanishing``, ``upright``, ``depth_model``.

Each answers per image with a unit down vector in the camera frame and a confidence in [0, 1], or
None (no answer); the geometry stage walks ``geometry.gravity_backends`` in order, takes the first
answer whose confidence reaches ``geometry.gravity_min_confidence``, and combines ``floor`` and
``vanishing`` when both answer (:func:`datagen.lifting.geometry.combine_gravity`).

- ``dataset``: the gravity a source gave (Omni3D ``gravity_cam``, our extension).
- ``floor``: the normal of the RANSAC floor plane of the back-projected depth
  (:func:`datagen.geometry.gravity.fit_ground_plane_ransac`, settings ``geometry.gravity_*`` and
  ``geometry.floor_*``); accepted with at least ``min_floor_inliers`` inliers; confidence =
  ``floor_max_confidence`` x min(1, the inliers' share of the depth points / ``floor_full_share``).
- ``vanishing``: the vertical vanishing point of the image's line segments
  (:mod:`datagen.geometry.vanishing`, settings ``[geometry.vanishing]``), CPU only.
- ``upright``: a level camera, (0, 1, 0); always answers.
- ``depth_model``: the gravity the depth backend gives (an import's), when it has one.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.geometry.camera import backproject_depth, scale_intrinsics
from datagen.geometry.gravity import fit_ground_plane_ransac
from datagen.geometry.vanishing import detect_segments, vertical_vanishing_gravity
from datagen.models.base import GravityBackend, GravityOutput, ImageInput

UP_RIGHT = np.array([0.0, 1.0, 0.0])


class DatasetGravity(GravityBackend):
    name = "dataset"
    description = "the gravity a source gave (Omni3D gravity_cam)"

    def estimate(self, images, depth_m, K_px, rngs) -> list[GravityOutput]:
        out = []
        for im in images:
            g = im.row.get("gravity_cam")
            out.append(GravityOutput(np.asarray(g, dtype=np.float64) if g is not None else None))
        return out


class DepthModelGravity(GravityBackend):
    name = "depth_model"
    description = "the gravity the depth backend gives (an import's), when it has one"

    def estimate(self, images, depth_m, K_px, rngs) -> list[GravityOutput]:
        return [GravityOutput(None if im.depth is None or im.depth.gravity_cam is None
                              else np.asarray(im.depth.gravity_cam, dtype=np.float64)) for im in images]


class UprightGravity(GravityBackend):
    name = "upright"
    description = "a level camera: gravity (0, 1, 0)"

    def estimate(self, images, depth_m, K_px, rngs) -> list[GravityOutput]:
        return [GravityOutput(UP_RIGHT.copy()) for _ in images]


class FloorGravity(GravityBackend):
    """The floor plane's normal. Its settings are the ``[geometry]`` floor keys (the plane is also
    recorded for the fitters when gravity comes from another backend), read at setup."""

    name = "floor"
    description = "normal of the RANSAC floor plane of the depth (settings: geometry.gravity_*, floor_*)"

    def setup(self, config: Config) -> None:
        super().setup(config)
        self.geo = config["geometry"]

    def fit(self, depth_m: np.ndarray, K_px: np.ndarray, rng: np.random.Generator,
            approx_down: np.ndarray | None = None) -> GravityOutput:
        """One image: depth (h, w) m and K (3, 3) at that resolution; ``approx_down`` (3,) centres the
        search (default: a level camera)."""
        cfg = self.geo
        approx = UP_RIGHT if approx_down is None else np.asarray(approx_down, dtype=np.float64)
        pts, _ = backproject_depth(depth_m, K_px, stride=max(1, cfg.gravity_stride))
        normal, offset, n_in = fit_ground_plane_ransac(
            pts, approx_down=approx, max_angle_deg=cfg.gravity_max_angle_deg,
            distance_threshold=cfg.gravity_distance_m, iterations=cfg.gravity_iterations,
            rng=rng, max_below_share=cfg.floor_max_below_share,
        )
        n_pts = max(1, int(np.all(np.isfinite(pts), axis=1).sum()))
        diag = {"inliers": float(n_in), "points": float(n_pts)}
        if n_in < cfg.min_floor_inliers or not np.isfinite(offset):
            return GravityOutput(None, 0.0, None, diag)
        conf = cfg.floor_max_confidence * min(1.0, (n_in / n_pts) / cfg.floor_full_share)
        return GravityOutput(np.asarray(normal, dtype=np.float64), float(conf),
                             (np.asarray(normal, dtype=np.float64), float(offset)), diag)

    def estimate(self, images, depth_m, K_px, rngs, approx_down=None) -> list[GravityOutput]:
        approx_down = approx_down or [None] * len(images)
        return [self.fit(d, K, r, a) for d, K, r, a in zip(depth_m, K_px, rngs, approx_down, strict=True)]


class VanishingSettings(Section):
    """Gravity from the vertical vanishing point of the image's line segments (CPU)."""

    max_tilt_deg: float = Field(40.0, gt=0, lt=90, description="vertical directions within this angle of the "
                                "camera's down axis are considered (the camera's roll + pitch)")
    inlier_deg: float = Field(1.5, gt=0, description="a segment supports a vanishing point when its direction "
                              "points at it within this angle")
    min_length_rel: float = Field(0.025, ge=0, description="shortest segment used, share of the image diagonal")
    iterations: int = Field(512, gt=0, description="RANSAC hypotheses (segment pairs)")
    min_inliers: int = Field(4, ge=2, description="fewer supporting segments: no answer")
    full_inliers: int = Field(12, ge=1, description="supporting segments for full confidence")
    max_side: int = Field(1024, ge=64, description="the image is analysed at most this long (px)")


class VanishingGravity(GravityBackend):
    name = "vanishing"
    description = "vertical vanishing point of LSD line segments (ours, CPU)"
    config_model = VanishingSettings
    requires = ("cv2",)
    needs_rgb = True

    def estimate(self, images: list[ImageInput], depth_m, K_px, rngs) -> list[GravityOutput]:
        return [self._one(im, d.shape, K, r) for im, d, K, r in zip(images, depth_m, K_px, rngs, strict=True)]

    def _one(self, im: ImageInput, work_hw: tuple[int, int], K_work: np.ndarray,
             rng: np.random.Generator) -> GravityOutput:
        import cv2

        s: VanishingSettings = self.settings  # type: ignore[assignment]
        if im.rgb is None:
            raise ValueError(f"{im.image_id}: the vanishing backend needs the image's pixels")
        rgb = im.rgb
        H, W = rgb.shape[:2]
        scale = min(1.0, s.max_side / max(H, W))
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        h, w = round(H * scale), round(W * scale)
        if scale < 1.0:
            gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
        K = scale_intrinsics(K_work, w / work_hw[1], h / work_hw[0])
        seg = detect_segments(gray, s.min_length_rel * float(np.hypot(h, w)))
        res = vertical_vanishing_gravity(seg, K, max_tilt_deg=s.max_tilt_deg, inlier_deg=s.inlier_deg,
                                         iterations=s.iterations, min_inliers=s.min_inliers,
                                         full_inliers=s.full_inliers, rng=rng)
        if res is None:
            return GravityOutput(None, 0.0, diagnostics={"segments": float(len(seg))})
        return GravityOutput(res.gravity_cam, res.confidence, diagnostics={
            "segments": float(len(seg)), "inliers": float(res.inliers), "candidates": float(res.candidates),
            "share": res.share})
