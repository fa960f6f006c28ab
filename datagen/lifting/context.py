"""What the generators of one image share, and the candidate rows they become.

Everything here is at the image's working resolution (recorded in ``geometry``: the SR image's, else the depth map's):
2D boxes (XYXY px) and masks are rescaled from the original image; ``K`` (3, 3) maps camera
points (metres, x right, y down, z forward) to working pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel

from datagen.geometry.boxes import canonicalize
from datagen.geometry.camera import resize_nearest, scale_boxes_xyxy
from datagen.ingest.masks import decode_mask
from datagen.lifting.object_points import ObjectPoints
from datagen.lifting.points_artifact import load_object_points, save_points_artifact
from datagen.lifting.ransac_pca import FitResult
from datagen.store import Workspace
from schemas import RawCandidateRow

__all__ = ["ImageContext", "ObjectTarget", "fit_to_row", "load_image_context", "load_object_points", "mask_at",
           "outline_shape", "save_points_artifact"]


@dataclass
class ImageContext:
    """One image at the working resolution: depth (h, w) metres, K (3, 3), gravity (3,) down,
    per-object masks (h, w) bool or None and boxes (4,) XYXY px, the floor plane (normal, offset m)."""

    image: dict[str, Any]
    geometry: dict[str, Any]
    depth_m: np.ndarray
    K: np.ndarray
    gravity: np.ndarray
    masks: dict[str, np.ndarray | None]
    boxes: dict[str, np.ndarray]
    floor: tuple[np.ndarray, float] | None

    def sparse(self, max_valid_share: float) -> bool:
        """Whether the depth map is sparse (LiDAR returns): its valid share is at most ``max_valid_share``."""
        share = self.geometry.get("valid_depth_share")
        if share is None:
            share = float(np.mean(np.isfinite(self.depth_m) & (self.depth_m > 0)))
        return float(share) <= max_valid_share


@dataclass
class ObjectTarget:
    """One object a generator fits: its ``objects`` row, its cleaned points, and the generator's own
    random stream (seeded from (workspace seed, annotation id, generator))."""

    obj: dict[str, Any]
    points: ObjectPoints
    rng: np.random.Generator

    @property
    def annotation_id(self) -> str:
        return self.obj["annotation_id"]


def mask_at(rle: str, height: int, width: int, out_w: int, out_h: int) -> np.ndarray:
    """COCO compressed RLE at (height, width) -> bool mask (out_h, out_w), nearest-neighbour resized under
    the pixel-centre convention (:func:`resize_nearest`: an integer upscale by f makes f x f blocks)."""
    return resize_nearest(decode_mask(rle, height, width).astype(bool), (out_w, out_h))


def load_image_context(ws: Workspace, image: dict, geometry: dict, objects: list[dict]) -> ImageContext:
    """The context of one image from its ``images`` and ``geometry`` rows and its ``objects`` rows."""
    depth = np.load(ws.abspath(geometry["depth_artifact"]))
    w, h = geometry["working_width"], geometry["working_height"]
    sx, sy = w / image["width"], h / image["height"]
    masks: dict[str, np.ndarray | None] = {}
    boxes: dict[str, np.ndarray] = {}
    for o in objects:
        boxes[o["annotation_id"]] = scale_boxes_xyxy(np.asarray(o["bbox_xyxy"], dtype=np.float64), sx, sy)
        rle = o.get("mask_rle")
        masks[o["annotation_id"]] = mask_at(rle, image["height"], image["width"], w, h) if rle else None
    floor = None
    if geometry.get("floor_normal") is not None:
        floor = (np.asarray(geometry["floor_normal"], dtype=np.float64), float(geometry["floor_offset_m"]))
    return ImageContext(image, geometry, depth, np.asarray(geometry["K_px"], dtype=np.float64),
                        np.asarray(geometry["gravity_cam"], dtype=np.float64), masks, boxes, floor)


def fit_to_row(fit: FitResult, obj: dict, generator: str, pts: ObjectPoints, model=RawCandidateRow, step="raw",
               **extra) -> BaseModel:
    """A canonicalised candidate row of ``model`` for one generator's box of one object."""
    dims, R = canonicalize(fit.dimensions, fit.R)
    return model(
        candidate_id=f"{obj['annotation_id']}|{generator}", annotation_id=obj["annotation_id"],
        image_id=obj["image_id"], shard=obj["shard"], generator=generator, step=step,
        center_cam=[float(x) for x in fit.center], dimensions=[float(x) for x in dims],
        R_cam=[[float(x) for x in r] for r in R], n_points=int(pts.n_points),
        occlusion_ratio=float(pts.occlusion_ratio),
        diagnostics={k: float(v) for k, v in (fit.diagnostics or {}).items() if np.isfinite(v)}, **extra,
    )


def outline_shape(candidate: dict) -> str:
    """"cylinder" for a candidate its generator fitted as round (diagnostic ``round`` = 1), else "cuboid"."""
    return "cylinder" if dict(candidate.get("diagnostics") or {}).get("round", 0.0) >= 0.5 else "cuboid"
