"""What the VLM sees: crops around a 2D box (the box drawn in yellow, optionally a candidate's
wireframe) and whole images, from :mod:`datagen.render`.

Frames: 2D boxes XYXY px of the original image; K_work (3, 3) maps camera points to the working
resolution (``geometry``), rescaled here to the original image the crop is cut from; boxes are
center (3,) m, dimensions (W, H, L) m, R_cam (3, 3) in the camera frame.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from datagen.geometry.camera import scale_intrinsics
from datagen.render import crop_view, draw_boxes, letter_rgb, resize_view
from datagen.render.show import load_image

IMAGE_BATCH = 64  # images whose requests are built and sent together (bounds the encoded crops in memory)


def iter_image_batches(rows: list[dict], key: str = "image_id", size: int = IMAGE_BATCH) -> Iterator[list[list[dict]]]:
    """``rows`` (sorted by ``key``) grouped per image, ``size`` images per batch."""
    groups: list[list[dict]] = []
    for r in rows:
        if groups and groups[-1][0][key] == r[key]:
            groups[-1].append(r)
        else:
            if len(groups) == size:
                yield groups
                groups = []
            groups.append([r])
    if groups:
        yield groups


def image_rgb(row: dict) -> np.ndarray:
    """The image file of an ``images`` row as (H, W, 3) uint8 RGB (ShowError naming it when unreadable)."""
    return load_image(row["file_path"], int(row["width"]), int(row["height"]), row["image_id"])


def original_K(row: dict) -> np.ndarray:
    """K of the original image from the working K of ``geometry`` (row has K_px, working and image sizes)."""
    K_work = np.asarray(row["K_px"], dtype=np.float64)
    return scale_intrinsics(K_work, int(row["width"]) / int(row["working_width"]),
                            int(row["height"]) / int(row["working_height"]))


def box_crop(rgb: np.ndarray, box_xyxy, margin: float, out_side: int) -> np.ndarray:
    """The crop around the 2D box with the box drawn in yellow (the depicted filter's input)."""
    view = crop_view(rgb, np.eye(3), np.asarray(box_xyxy, dtype=np.float64), margin=margin, out_side=out_side)
    return draw_boxes(view.image, view.K, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                      np.zeros((0, 3)), target_xyxy=view.map_xyxy(np.asarray(box_xyxy, dtype=np.float64)))


def wireframe_crop(rgb: np.ndarray, K_orig: np.ndarray, box_xyxy, center, dims, R, margin: float,
                   out_side: int) -> np.ndarray:
    """The crop around the 2D box (yellow) with one candidate's projected wireframe (letter A's colour)."""
    box = np.asarray(box_xyxy, dtype=np.float64)
    view = crop_view(rgb, K_orig, box, margin=margin, out_side=out_side)
    c = np.asarray(center, dtype=np.float64).reshape(1, 3)
    d = np.asarray(dims, dtype=np.float64).reshape(1, 3)
    rot = np.asarray(R, dtype=np.float64).reshape(1, 3, 3)
    return draw_boxes(view.image, view.K, c, d, rot, np.array([letter_rgb("A")]), target_xyxy=view.map_xyxy(box))


def whole_image(rgb: np.ndarray, max_side: int) -> np.ndarray:
    """The image downscaled to ``max_side`` (the composite filter's input)."""
    return resize_view(rgb, np.eye(3), max_side).image
