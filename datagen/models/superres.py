"""Super-resolution backends without a model: ``none`` and ``lanczos``; the resampling every SR backend shares.

Images are (H, W, 3) uint8 RGB; sizes are (w, h) px. An SR image covers the same field of view as
its input, so under the pixel-centre convention a pixel (u, v) of the input lands at
((u + 0.5) sx - 0.5, (v + 0.5) sy - 0.5) with sx = w_out / w_in, sy = h_out / h_in — which is
what ``cv2.resize`` samples, and what :func:`datagen.geometry.camera.scale_intrinsics` applies to K.
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import Field

from datagen.config import Section
from datagen.models.base import SuperResBackend


def resample_to(image: np.ndarray, size: tuple[int, int], upscale: int = cv2.INTER_LANCZOS4) -> np.ndarray:
    """``image`` (h, w, 3) uint8 resized to ``size`` (w, h): area averaging where it shrinks (no
    aliasing), ``upscale`` (Lanczos) where it grows, unchanged where it already has that size."""
    w, h = int(size[0]), int(size[1])
    if image.shape[1] == w and image.shape[0] == h:
        return image
    shrink = w <= image.shape[1] and h <= image.shape[0]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else upscale)


def check_sr_output(out: np.ndarray, size: tuple[int, int], what: str) -> np.ndarray:
    """A backend's output as (h, w, 3) uint8 at ``size``, or a ValueError naming ``what`` (the image)."""
    a = np.asarray(out)
    w, h = size
    if a.shape != (h, w, 3):
        raise ValueError(f"{what}: the super-resolution output is {a.shape}, expected {(h, w, 3)}")
    if a.dtype != np.uint8:
        raise ValueError(f"{what}: the super-resolution output is {a.dtype}, expected uint8")
    return a


class NoneSuperRes(SuperResBackend):
    """No super-resolution: the geometry stage reads the original image."""

    name = "none"
    description = "no super-resolution: the original image (the CPU default)"

    def upscale(self, images: list[np.ndarray], sizes: list[tuple[int, int]]) -> list[np.ndarray]:
        for im, (w, h) in zip(images, sizes, strict=True):
            if (w, h) != (im.shape[1], im.shape[0]):
                raise ValueError(f"superres backend 'none' makes no {w}x{h} image of a {im.shape[1]}x{im.shape[0]} one")
        return list(images)


class LanczosSettings(Section):
    """Lanczos resampling (OpenCV), any factor."""

    batch_size: int = Field(16, gt=0, description="images per call")


class LanczosSuperRes(SuperResBackend):
    """Lanczos-4 interpolation (8x8 taps): sharper than bicubic, adds no detail; the model-free baseline."""

    name = "lanczos"
    description = "Lanczos-4 resampling (OpenCV), any factor; adds no detail"
    config_model = LanczosSettings
    requires = ("cv2",)

    def upscale(self, images: list[np.ndarray], sizes: list[tuple[int, int]]) -> list[np.ndarray]:
        return [resample_to(im, s) for im, s in zip(images, sizes, strict=True)]
