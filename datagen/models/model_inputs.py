"""What the model generators feed their models: the image's pixels, masks and intrinsics at the
original resolution (models run on the original image; our lifting works at the working
resolution of ``geometry``).

Frames: camera frame x right, y down, z forward, metres; K (3, 3) maps camera points to pixels of
the resolution it belongs to; masks (H, W) bool; 2D boxes XYXY px.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from datagen.geometry.camera import scale_intrinsics
from datagen.lifting.context import ImageContext, mask_at

__all__ = ["load_rgb", "original_box", "original_K", "original_mask", "to_numpy"]


def load_rgb(ctx: ImageContext) -> np.ndarray:
    """The image's pixels (H, W, 3) uint8 at its original resolution (the ``images`` row's file)."""
    with Image.open(ctx.image["file_path"]) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def original_K(ctx: ImageContext) -> np.ndarray:
    """The workspace's K (3, 3) in pixels of the original image."""
    g = ctx.geometry
    return scale_intrinsics(ctx.K, ctx.image["width"] / g["working_width"], ctx.image["height"] / g["working_height"])


def original_mask(ctx: ImageContext, obj: dict) -> np.ndarray | None:
    """The object's mask (H, W) bool at the original resolution, or None (box-only)."""
    rle = obj.get("mask_rle")
    if not rle:
        return None
    w, h = ctx.image["width"], ctx.image["height"]
    return mask_at(rle, h, w, w, h)


def original_box(obj: dict) -> np.ndarray:
    """The object's 2D box (4,) XYXY px of the original image."""
    return np.asarray(obj["bbox_xyxy"], dtype=np.float64)


def to_numpy(x) -> np.ndarray:
    """A model output (torch tensor on any device, numpy, list) as a float64 numpy array."""
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float64)
