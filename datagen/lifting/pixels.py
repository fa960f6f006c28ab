"""Reading an image's pixels: the original file, or the super-resolved artifact the geometry stage reads."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from datagen.engine.contract import RowError

if TYPE_CHECKING:
    from datagen.store import Workspace


def load_rgb(row: dict[str, Any]) -> np.ndarray:
    """(H, W, 3) uint8 pixels of an image row, at its recorded size (raise RowError when unreadable)."""
    from PIL import Image

    path = Path(row["file_path"])
    try:
        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"))
    except Exception as e:  # noqa: BLE001 - any decoder failure is this image's
        raise RowError("unreadable_image", f"{path} ({row['image_id']}): cannot read the image: {e}") from None
    if rgb.shape[:2] != (row["height"], row["width"]):
        raise RowError("image_size_mismatch", f"{path} ({row['image_id']}): the file is {rgb.shape[1]}x{rgb.shape[0]} "
                       f"px, ingest recorded {row['width']}x{row['height']}")
    return rgb


def encode_png(rgb: np.ndarray) -> bytes:
    """(h, w, 3) uint8 RGB -> PNG bytes (lossless; fast compression: SR images are large and written once)."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def load_sr_rgb(ws: Workspace, sr: dict[str, Any]) -> np.ndarray:
    """(sr_height, sr_width, 3) uint8 RGB of a ``superres`` row's artifact (RowError when unreadable or
    not of the recorded size)."""
    import cv2

    path = ws.abspath(sr["sr_artifact"])
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RowError("unreadable_sr_image", f"{path} ({sr['image_id']}): cannot read the super-resolved image")
    if bgr.shape[:2] != (sr["sr_height"], sr["sr_width"]):
        raise RowError("sr_size_mismatch", f"{path} ({sr['image_id']}): the SR image is {bgr.shape[1]}x{bgr.shape[0]} "
                       f"px, superres recorded {sr['sr_width']}x{sr['sr_height']}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
