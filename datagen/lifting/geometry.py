"""Per-image geometry: metric depth, the working resolution, intrinsics and gravity.

- Depth comes from the configured depth backend (``sensor``: the ingested depth map). The working
  resolution is the depth map's; K is rescaled to it.
- Intrinsics: the dataset's K; else an EXIF focal length; else focal = max(H, W) with the
  principal point at the centre. ``K_source`` says which.
- Gravity: the dataset's when given; else a RANSAC floor-plane fit on the back-projected depth
  (accepted when it has at least ``min_floor_inliers`` inliers); else an upright camera. The
  floor plane is recorded in every case (objects standing on it extend down to it).
- Depth is stored once per image as a content-addressed float32 .npy artifact in metres.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from pydantic import Field, field_validator

from datagen.config import Section
from datagen.geometry.camera import backproject_depth, default_intrinsics, scale_intrinsics
from datagen.geometry.gravity import fit_ground_plane_ransac
from datagen.models.base import DepthBackend, ImageInput
from datagen.models.registry import check_backend_name
from datagen.store import Workspace
from schemas import GeometryRow


class GeometryConfig(Section):
    """Depth, intrinsics and gravity per image."""

    depth_backend: str = Field(
        "sensor", description="depth backend (see `datagen backends list`): sensor = the dataset's depth map"
    )
    use_dataset_intrinsics: bool = Field(True, description="use the dataset's K when it has one")
    use_dataset_gravity: bool = Field(True, description="use the dataset's gravity when it has one")
    estimate_gravity: bool = Field(True, description="fit the floor plane when the dataset gives no gravity")
    gravity_max_angle_deg: float = Field(
        30.0, gt=0.0, le=90.0, description="floor normals within this angle of the camera's down"
    )
    gravity_distance_m: float = Field(0.03, gt=0.0, description="RANSAC inlier distance to the floor plane")
    gravity_iterations: int = Field(
        256, ge=1, le=100_000, description="RANSAC hypotheses for the floor plane"
    )
    min_floor_inliers: int = Field(300, ge=0, description="fewer floor inliers than this: assume an upright camera")
    gravity_stride: int = Field(4, ge=1, description="pixel stride of the point cloud used for the floor fit")
    floor_max_below_share: float | None = Field(
        0.02, ge=0.0, le=1.0,
        description="(ours) the floor is the lowest large surface: a plane with more than this share of the low points "
        "under it is refused (a bed or table top filling the view); none: the plane with most inliers",
    )

    @field_validator("depth_backend")
    @classmethod
    def _registered(cls, name: str) -> str:
        return check_backend_name("depth", name)


FACTS = ("K_px", "gravity_cam", "depth_path", "depth_scale")


def merge_source_facts(sources: list[dict]) -> dict[str, dict[str, Any]]:
    """image_id -> camera/depth facts, each the first one given over the image's sources in ingest order
    (so COCO images gain the depth and K of an Omni3D file ingested later)."""
    out: dict[str, dict[str, Any]] = {}
    for r in sorted(sources, key=lambda r: (r["image_id"], r["ingest_batch"], r["source"])):
        f = out.setdefault(r["image_id"], dict.fromkeys(FACTS))
        if f["depth_path"] is None and r.get("depth_path"):
            f["depth_path"], f["depth_scale"] = r["depth_path"], r.get("depth_scale")
        for k in ("K_px", "gravity_cam"):
            if f[k] is None and r.get(k) is not None:
                f[k] = r[k]
    return out


def save_depth_artifact(ws: Workspace, depth_m: np.ndarray) -> str:
    """Depth as a content-addressed float32 .npy in metres; returns its workspace-relative path."""
    buf = io.BytesIO()
    np.save(buf, depth_m.astype(np.float32), allow_pickle=False)
    return ws.write_artifact("depth", buf.getvalue(), ".npy")


def image_geometry(ws: Workspace, image: dict[str, Any], cfg: GeometryConfig, depth_backend: DepthBackend,
                   rng: np.random.Generator) -> GeometryRow:
    """The ``geometry`` row of one image (``image``: its images row merged with its source facts)."""
    depth = depth_backend.predict([ImageInput(image["image_id"], image)])[0].depth_m
    h, w = depth.shape
    sx, sy = w / image["width"], h / image["height"]

    if cfg.use_dataset_intrinsics and image.get("K_px") is not None:
        K0, k_source = np.asarray(image["K_px"], dtype=np.float64), "dataset"
    elif image.get("exif_focal_px"):
        f = float(image["exif_focal_px"])
        K0 = np.array([[f, 0, (image["width"] - 1) / 2], [0, f, (image["height"] - 1) / 2], [0, 0, 1.0]])
        k_source = "exif"
    else:
        K0, k_source = default_intrinsics(image["width"], image["height"]), "default"
    K = scale_intrinsics(K0, sx, sy)

    # The floor plane gives gravity when the dataset has none, and tells the fitters where the
    # floor is (objects standing on it extend down to it) in every case.
    inliers, floor_normal, floor_offset = None, None, None
    g_data = image.get("gravity_cam") if cfg.use_dataset_gravity else None
    if cfg.estimate_gravity or g_data is not None:
        approx = np.asarray(g_data, dtype=np.float64) if g_data is not None else np.array([0.0, 1.0, 0.0])
        pts, _ = backproject_depth(depth, K, stride=max(1, cfg.gravity_stride))
        normal, offset, n_in = fit_ground_plane_ransac(
            pts, approx_down=approx, max_angle_deg=cfg.gravity_max_angle_deg,
            distance_threshold=cfg.gravity_distance_m, iterations=cfg.gravity_iterations,
            rng=rng, max_below_share=cfg.floor_max_below_share,
        )
        inliers = int(n_in)
        if n_in >= cfg.min_floor_inliers and np.isfinite(offset):
            floor_normal, floor_offset = [float(x) for x in normal], float(offset)
    if g_data is not None:
        g, g_source = np.asarray(g_data, dtype=np.float64), "dataset"
    elif floor_normal is not None:
        g, g_source = np.asarray(floor_normal), "estimated"
    else:
        g, g_source = np.array([0.0, 1.0, 0.0]), "upright"
    g = g / np.linalg.norm(g)
    valid = float(np.mean(np.isfinite(depth) & (depth > 0)))
    return GeometryRow(
        image_id=image["image_id"], shard=image["shard"], depth_artifact=save_depth_artifact(ws, depth),
        depth_backend=cfg.depth_backend, working_width=w, working_height=h, working_scale=float(sx),
        K_px=K.tolist(), K_source=k_source, gravity_cam=g.tolist(), gravity_source=g_source,
        gravity_inliers=inliers, floor_normal=floor_normal, floor_offset_m=floor_offset,
        valid_depth_share=valid,
    )
