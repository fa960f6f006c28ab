"""Intrinsics backends without a model: ``dataset``, ``exif``, ``depth_model`` and ``fallback``.

Each answers with K (3, 3) px at the image's *original* resolution (pixel-centre convention of
:mod:`datagen.geometry.camera`), or None when it has no answer for that image; the geometry stage
walks ``geometry.intrinsics_backends`` in order and takes the first answer.

- ``dataset``: the K a source gave (Omni3D ``K``, ingested into ``image_sources.K_px``).
- ``exif``: focal from the photo's EXIF (ingest records ``images.exif_focal_px``), principal point at
  the centre.
- ``depth_model``: the K the depth backend gives (MoGe-2's prediction, an import's K), rescaled from
  the working resolution to the original one.
- ``fallback``: focal max(H, W) px, principal point at the centre (:func:`default_intrinsics`).
"""

from __future__ import annotations

import numpy as np

from datagen.geometry.camera import default_intrinsics, scale_intrinsics
from datagen.models.base import ImageInput, IntrinsicsBackend, IntrinsicsOutput


class DatasetIntrinsics(IntrinsicsBackend):
    name = "dataset"
    description = "the K a source gave (ingest omni3d)"

    def estimate(self, images: list[ImageInput]) -> list[IntrinsicsOutput]:
        out = []
        for im in images:
            K = im.row.get("K_px")
            out.append(IntrinsicsOutput(np.asarray(K, dtype=np.float64) if K is not None else None))
        return out


class ExifIntrinsics(IntrinsicsBackend):
    name = "exif"
    description = "focal length from the photo's EXIF, principal point at the centre"

    def estimate(self, images: list[ImageInput]) -> list[IntrinsicsOutput]:
        out = []
        for im in images:
            f, w, h = im.row.get("exif_focal_px"), im.row["width"], im.row["height"]
            if not f:
                out.append(IntrinsicsOutput(None))
                continue
            f = float(f)
            out.append(IntrinsicsOutput(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])))
        return out


class DepthModelIntrinsics(IntrinsicsBackend):
    name = "depth_model"
    description = "the K the depth backend gives (MoGe-2's prediction, an import's K)"

    def estimate(self, images: list[ImageInput]) -> list[IntrinsicsOutput]:
        out = []
        for im in images:
            d = im.depth
            if d is None or d.K_px is None:
                out.append(IntrinsicsOutput(None))
                continue
            h, w = d.depth_m.shape
            out.append(IntrinsicsOutput(scale_intrinsics(d.K_px, im.row["width"] / w, im.row["height"] / h)))
        return out


class FallbackIntrinsics(IntrinsicsBackend):
    name = "fallback"
    description = "focal max(H, W) px, principal point at the centre"

    def estimate(self, images: list[ImageInput]) -> list[IntrinsicsOutput]:
        return [IntrinsicsOutput(default_intrinsics(im.row["width"], im.row["height"])) for im in images]
