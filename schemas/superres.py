"""Rows of the super-resolution table: per image, the SR image the geometry stage reads, or none."""

from __future__ import annotations

from pydantic import Field

from schemas.base import Row


class SuperResRow(Row):
    """Per image: the super-resolved image (same field of view, more pixels) and its exact scale.

    ``scale_x`` / ``scale_y`` = ``sr_width / width`` / ``sr_height / height`` of the original image;
    pixel quantities map between the two under the pixel-centre convention, u' = (u + 0.5) s - 0.5
    (:func:`datagen.geometry.camera.scale_intrinsics`).
    """

    table_name = "superres"
    primary_key = ("image_id",)

    image_id: str
    shard: int
    backend: str = Field(description="the superres backend that made the SR image ([superres] backend)")
    sr_artifact: str | None = Field(None, description="workspace-relative PNG, RGB uint8 at sr_width x sr_height; "
                                    "none: the original image is used (see skipped)")
    sr_width: int = Field(description="width of the image the geometry stage reads, px")
    sr_height: int = Field(description="height of the image the geometry stage reads, px")
    scale_x: float = Field(description="sr_width / the original width")
    scale_y: float = Field(description="sr_height / the original height")
    skipped: str | None = Field(None, description="why no SR image was made (backend none, already at "
                                "max_long_edge)")

