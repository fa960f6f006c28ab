"""Stage `geometry`: per image, metric depth, the working resolution, intrinsics and gravity.

- Depth backend ``sensor`` reads the ingested depth map (the model backends — MoGe-2 — need a GPU
  machine and are not implemented yet; choosing one is a clear error).
- Intrinsics: the dataset's K; else an EXIF focal length; else focal = max(H, W) with the
  principal point at the centre. ``K_source`` says which.
- Gravity: the dataset's when given; else a RANSAC floor-plane fit on the back-projected depth
  (accepted when it has at least ``min_floor_inliers`` inliers); else an upright camera.
- The working resolution is the depth map's; K is rescaled to it. Depth is stored once per image as
  a content-addressed float32 .npy artifact in metres.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from datagen.config import Config, register_section
from datagen.engine import RowError, ShardStage, register_stage, rng_for
from datagen.geometry.camera import backproject_depth, default_intrinsics, scale_intrinsics
from datagen.geometry.gravity import fit_ground_plane_ransac
from datagen.store import Workspace
from schemas import GeometryRow


class GeometryConfig(BaseModel):
    """Depth, intrinsics and gravity per image."""

    depth_backend: str = Field("sensor", description="sensor (the dataset's depth map) | moge2 (GPU; not yet)")
    use_dataset_intrinsics: bool = Field(True, description="use the dataset's K when it has one")
    use_dataset_gravity: bool = Field(True, description="use the dataset's gravity when it has one")
    estimate_gravity: bool = Field(True, description="fit the floor plane when the dataset gives no gravity")
    gravity_max_angle_deg: float = Field(30.0, description="floor normals within this angle of the camera's down")
    gravity_distance_m: float = Field(0.03, description="RANSAC inlier distance to the floor plane")
    gravity_iterations: int = Field(256, description="RANSAC hypotheses for the floor plane")
    min_floor_inliers: int = Field(300, description="fewer floor inliers than this: assume an upright camera")
    gravity_stride: int = Field(4, description="pixel stride of the point cloud used for the floor fit")
    floor_max_below_share: float | None = Field(
        0.02, ge=0.0, le=1.0,
        description="(ours) the floor is the lowest large surface: a plane with more than this share of the low points "
        "under it is refused (a bed or table top filling the view); none: the plane with most inliers",
    )


register_section("geometry", GeometryConfig)


def load_sensor_depth(path: str, scale: float | None) -> np.ndarray:
    """Depth file -> float32 metres (H, W); 0 where there is no measurement."""
    from datagen.ingest.depth_files import load_depth_m

    return load_depth_m(Path(path), scale if scale is not None else 0.001)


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


@register_stage
class GeometryStage(ShardStage):
    name = "geometry"
    version = 2  # 2: the floor plane is the lowest large surface (floor_max_below_share)
    inputs = ("images", "image_sources")
    outputs = (GeometryRow,)
    config_section = "geometry"

    def setup(self, config: Config) -> None:
        cfg: GeometryConfig = config["geometry"]  # type: ignore[assignment]
        if cfg.depth_backend != "sensor":
            raise NotImplementedError(
                f"not implemented: depth backend {cfg.depth_backend!r} (MoGe-2 needs a GPU machine and its "
                "checkpoint); use geometry.depth_backend=sensor with ingested depth maps"
            )

    def items(self, inputs, config):
        facts = merge_source_facts(inputs["image_sources"].to_pylist())
        for r in inputs["images"].to_pylist():
            yield r["image_id"], {**r, **facts.get(r["image_id"], {})}

    def process(self, image: dict[str, Any], config: Config) -> list[GeometryRow]:
        cfg: GeometryConfig = config["geometry"]  # type: ignore[assignment]
        ws = self.ws
        if not image.get("depth_path"):
            raise RowError(
                "no_depth",
                f"{image['file_path']} ({image['image_id']}): no depth map; the sensor backend needs one "
                "(datagen ingest omni3d --depth DIR)",
            )
        # Missing measurements are stored as 0 (NaN would leak into exports and sums).
        depth = np.nan_to_num(load_sensor_depth(image["depth_path"], image.get("depth_scale")), nan=0.0)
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
                rng=rng_for(config.workspace.seed, image["image_id"]), max_below_share=cfg.floor_max_below_share,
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
        return [GeometryRow(
            image_id=image["image_id"], shard=image["shard"], depth_artifact=save_depth_artifact(ws, depth),
            depth_backend=cfg.depth_backend, working_width=w, working_height=h, working_scale=float(sx),
            K_px=K.tolist(), K_source=k_source, gravity_cam=g.tolist(), gravity_source=g_source,
            gravity_inliers=inliers, floor_normal=floor_normal, floor_offset_m=floor_offset,
            valid_depth_share=valid,
        )]
