"""Depth backend ``sensor``: the dataset's own depth map (RGB-D or projected LiDAR), as ingested.

Ingest records each image's depth file and its scale (``image_sources.depth_path`` / ``depth_scale``);
this backend reads it as float32 metres (uint16 PNG x scale, ``.npz`` millimetres, ``.npy`` metres;
0, non-finite or beyond ``max_depth_m`` = no measurement) at the depth map's own resolution, which
becomes the image's working resolution. Its one setting is ``[geometry.sensor] max_depth_m``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field

from datagen.config import Section
from datagen.engine.contract import RowError
from datagen.ingest.depth_files import DEFAULT_MAX_DEPTH_M, load_depth_m
from datagen.models.base import DepthBackend, DepthOutput, ImageInput


class SensorDepthConfig(Section):
    """The dataset's depth maps: which values are measurements."""

    max_depth_m: float = Field(
        DEFAULT_MAX_DEPTH_M, gt=0,
        description="(ours) depth values beyond this many metres are no measurement (a corrupt or sentinel value "
        "such as 1e30 would become an absurd box); ingest refuses a map with none within it",
    )


class SensorDepth(DepthBackend):
    name = "sensor"
    description = "the dataset's depth map (ingest omni3d --depth DIR)"
    config_model = SensorDepthConfig

    def predict(self, images: list[ImageInput]) -> list[DepthOutput]:
        return [self._one(im) for im in images]

    def _one(self, im: ImageInput) -> DepthOutput:
        row = im.row
        if not row.get("depth_path"):
            raise RowError(
                "no_depth",
                f"{row['file_path']} ({im.image_id}): no depth map; the sensor backend needs one "
                "(datagen ingest omni3d --depth DIR)",
            )
        scale = row.get("depth_scale")
        max_depth = float(self.settings.max_depth_m)  # type: ignore[attr-defined]
        depth = load_depth_m(Path(row["depth_path"]), scale if scale is not None else 0.001, max_depth)
        # Missing measurements are stored as 0 (NaN would leak into exports and sums).
        return DepthOutput(np.nan_to_num(depth, nan=0.0))
