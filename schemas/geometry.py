"""Rows of the per-image geometry table: depth artifact, working resolution, intrinsics, gravity."""

from __future__ import annotations

import enum

from pydantic import Field

from schemas.base import Mat3, Row, Vec3


class KSource(enum.StrEnum):
    dataset = "dataset"
    exif = "exif"
    default = "default"
    model = "model"


class GravitySource(enum.StrEnum):
    dataset = "dataset"
    estimated = "estimated"
    upright = "upright"
    model = "model"


class GeometryRow(Row):
    """Per image: where its metric depth is, at which resolution we lift, and the camera."""

    table_name = "geometry"
    primary_key = ("image_id",)

    image_id: str
    shard: int
    depth_artifact: str = Field(description="workspace-relative .npy, float32 metres, working resolution")
    depth_backend: str
    working_width: int
    working_height: int
    working_scale: float = Field(description="working resolution / original image resolution")
    K_px: Mat3 = Field(description="intrinsics at the working resolution, pixels")
    K_source: KSource
    gravity_cam: Vec3 = Field(description="unit down vector in the camera frame")
    gravity_source: GravitySource
    gravity_inliers: int | None = Field(None, description="floor-plane RANSAC inliers when estimated")
    floor_normal: Vec3 | None = Field(None, description="floor plane normal (pointing down), when found")
    floor_offset_m: float | None = Field(None, description="floor plane: floor_normal . x = offset (camera height)")
    valid_depth_share: float = Field(description="share of working-resolution pixels with a depth value")
