"""Image files at ingest: file identity, the header or full decoding check, and EXIF focal length.

An image is keyed by its file identity, not by a dataset's id, so that COCO and LVIS (which list
the same files under their own records) share one image row.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field

from PIL import Image, UnidentifiedImageError

IDENTITY_BLOCK = 64 * 1024
VERIFY_MODES = ("full", "header", "none")
# 35 mm film diagonal: a 35 mm-equivalent focal length is defined against it.
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)
EXIF_IFD = 0x8769
TAG_FOCAL_35MM = 0xA405

# Decompression-bomb warnings are for untrusted uploads; dataset images can be large panoramas.
Image.MAX_IMAGE_PIXELS = None


def path_in_root(root: str, name: str) -> str | None:
    """``root``/``name`` normalised, or None when ``name`` is absolute or its ``..`` lead out of ``root``.

    The check is on the text of the name, the part an annotation file controls: symlinks inside
    ``root`` are followed (a dataset folder may link its images from another disk), a name from the file
    cannot leave the folder given as --images.
    """
    if not name or os.path.isabs(name):
        return None
    root = os.path.normpath(root)
    path = os.path.normpath(os.path.join(root, name))
    return path if path.startswith(root.rstrip(os.sep) + os.sep) else None


def outside_root(rec: ImageRecord, field: str, root: str) -> ImageRecord:
    """Fail ``rec`` whose ``field`` (file_name / file_path) names a file outside the images folder ``root``."""
    return rec.fail(
        "image_path_outside_root",
        f"image {rec.source_image_id}: {field} {rec.file_name!r} is absolute or leads out of the images folder "
        f"{root} (--images); skipped",
    )


def file_key(path: str) -> str:
    """blake2b of (file size, first 64 KiB, last 64 KiB): cheap to compute, stable across copies."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        h = hashlib.blake2b(digest_size=16)
        h.update(size.to_bytes(8, "little"))
        h.update(f.read(IDENTITY_BLOCK))
        if size > IDENTITY_BLOCK:
            f.seek(max(size - IDENTITY_BLOCK, IDENTITY_BLOCK))
            h.update(f.read(IDENTITY_BLOCK))
    return h.hexdigest()


def exif_focal_px(im: Image.Image) -> float | None:
    """Focal length in pixels from EXIF FocalLengthIn35mmFilm, when the file has it."""
    try:
        f35 = im.getexif().get_ifd(EXIF_IFD).get(TAG_FOCAL_35MM)
    except Exception:
        # Corrupt EXIF blocks are common in scraped images and say nothing about the pixels.
        return None
    if not f35:
        return None
    w, h = im.size
    return float(f35) * math.hypot(w, h) / FILM_DIAGONAL_MM


@dataclass(slots=True)
class ImageRecord:
    """One image as the annotation file lists it, filled in by the checks."""

    idx: int
    source_image_id: str
    file_name: str
    file_path: str
    width: int
    height: int
    not_exhaustive_category_ids: list[str] = field(default_factory=list)
    neg_category_ids: list[str] = field(default_factory=list)
    K_px: list[list[float]] | None = None
    gravity_cam: list[float] | None = None
    scene: str | None = None
    file_key: str = ""
    exif_focal_px: float | None = None
    depth_path: str | None = None
    depth_scale: float | None = None
    error_kind: str | None = None
    error_message: str | None = None
    alt_path: str | None = None

    def fail(self, kind: str, message: str) -> ImageRecord:
        self.error_kind = kind
        self.error_message = message
        return self


def check_image_file(rec: ImageRecord, verify: str) -> ImageRecord:
    """Fill ``file_key`` and ``exif_focal_px``, or mark the record failed (missing or unreadable, one
    kind for both; undecodable; of another size than the annotation file says). ``verify``: full | header | none.

    ``alt_path`` is tried when ``file_path`` does not exist (LVIS lists images by their COCO URL,
    whose folder, train2017/ or val2017/, may be under ``images_dir``)."""
    if rec.error_kind:  # failed when the record was read (a path outside --images, a bad K)
        return rec
    what = f"image {rec.source_image_id} ({rec.file_name})"
    if rec.alt_path and not os.path.exists(rec.file_path) and os.path.exists(rec.alt_path):
        rec.file_path = rec.alt_path
    try:
        rec.file_key = file_key(rec.file_path)
    except (OSError, ValueError):
        # One message for a missing and an unreadable file, so an annotation file cannot probe which
        # paths exist; ValueError: a name the OS refuses (an embedded NUL byte).
        return rec.fail("missing_image_file", f"{what}: file not found or not readable at {rec.file_path}")
    if verify == "none":
        return rec
    try:
        with Image.open(rec.file_path) as im:
            size = im.size
            if verify == "full":
                im.load()
            rec.exif_focal_px = exif_focal_px(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        how = "decode" if verify == "full" else "read the header of"
        return rec.fail("undecodable_image", f"{what}: cannot {how} {rec.file_path}: {e}")
    if size != (rec.width, rec.height):
        return rec.fail(
            "image_size_mismatch",
            f"{what}: the file is {size[0]}x{size[1]} but the annotation file says {rec.width}x{rec.height}",
        )
    return rec
