"""Rows of the per-image geometry table: depth artifact, working resolution, intrinsics, gravity."""

from __future__ import annotations

import re

from pydantic import Field, field_validator

from schemas.base import Mat3, Row, Vec3

# Values of the first geometry schema, read as the backend names that replaced them.
LEGACY_K_SOURCE = {"default": "fallback", "model": "depth_model"}
LEGACY_GRAVITY_SOURCE = {"estimated": "floor", "model": "perspectivefields"}
# A backend name (`datagen backends list`), or two joined by "+" where their answers were combined.
SOURCE_RE = re.compile(r"^[a-z0-9][a-z0-9_.-]*(\+[a-z0-9][a-z0-9_.-]*)*$")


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
    K_source: str = Field(description="the intrinsics backend that answered (geometry.intrinsics_backends)")
    gravity_cam: Vec3 = Field(description="unit down vector in the camera frame")
    gravity_source: str = Field(description="the gravity backend that answered (geometry.gravity_backends); "
                                "floor+vanishing where both were combined")
    gravity_inliers: int | None = Field(None, description="floor-plane RANSAC inliers when estimated")
    floor_normal: Vec3 | None = Field(None, description="floor plane normal (pointing down), when found")
    floor_offset_m: float | None = Field(None, description="floor plane: floor_normal . x = offset (camera height)")
    valid_depth_share: float = Field(description="share of working-resolution pixels with a depth value")

    @field_validator("K_source", mode="before")
    @classmethod
    def _k_source(cls, v: str) -> str:
        return _source(LEGACY_K_SOURCE.get(v, v), "K_source")

    @field_validator("gravity_source", mode="before")
    @classmethod
    def _gravity_source(cls, v: str) -> str:
        return _source(LEGACY_GRAVITY_SOURCE.get(v, v), "gravity_source")


def _source(v: str, field: str) -> str:
    if not isinstance(v, str) or not SOURCE_RE.match(v):
        raise ValueError(f"{field} {v!r} is not a backend name")
    return v
