"""Sensor depth maps shipped with a dataset: finding them, reading them into metres, checking them.

Formats: uint16 ``.png`` × a scale (0.001 by default: millimetres), ``.npz`` with key ``depth`` in
millimetres (WildDet3D's layout), ``.npy`` in metres. A value of 0, a non-finite value or one beyond
``max_depth_m`` (``geometry.sensor.max_depth_m``, default 1000 m: no sensor measures an object farther,
and a 1e30 m pixel would become a 1e29 m box) means "no measurement"; sparse maps (LiDAR) are valid as
long as some pixel is measured. Maps must hold real numbers (unsigned or signed integers, floats):
complex, boolean, date or time arrays are not depth.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

DEPTH_SUFFIXES = (".png", ".npz", ".npy")
NPZ_SCALE = 0.001
DEFAULT_MAX_DEPTH_M = 1000.0
MAX_DEPTH_KEY = "geometry.sensor.max_depth_m"


class DepthError(ValueError):
    """A depth map that cannot be this image's depth. ``kind`` names the problem."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def find_depth(depth_dir: Path, file_path: str) -> Path | None:
    """The depth file of an image: same relative path with a depth suffix, else same stem at the
    top of ``depth_dir`` (datasets ship both layouts; the relative form avoids stem clashes). A name
    whose ``..`` lead out of ``depth_dir`` (or an absolute one) is looked up by stem at the top only."""
    rel = Path(os.path.normpath(file_path))
    inside = not rel.is_absolute() and rel.parts[:1] != ("..",)
    for base in (depth_dir / rel.parent, depth_dir) if inside else (depth_dir,):
        for suffix in DEPTH_SUFFIXES:
            p = base / (rel.stem + suffix)
            if p.is_file():
                return p
    return None


def depth_scale_of(path: Path, png_scale: float) -> float:
    """Factor that turns the file's stored values into metres."""
    suffix = path.suffix.lower()
    if suffix == ".png":
        return png_scale
    if suffix == ".npz":
        return NPZ_SCALE
    return 1.0


def read_depth_raw(path: Path) -> np.ndarray:
    """The stored values (unscaled) as a 2D array."""
    suffix = path.suffix.lower()
    if suffix == ".png":
        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise DepthError("undecodable_depth", f"cannot decode depth PNG {path}")
        if a.dtype != np.uint16 and a.dtype != np.uint8:
            raise DepthError("undecodable_depth", f"depth PNG {path} has dtype {a.dtype}, expected uint16")
        if a.ndim != 2:
            raise DepthError("undecodable_depth", f"depth PNG {path} has {a.shape[2]} channels, expected 1")
        return a
    try:
        if suffix == ".npz":
            with np.load(path) as z:
                if "depth" not in z.files:
                    raise DepthError("undecodable_depth", f"{path} has no array 'depth' (keys: {z.files})")
                a = z["depth"]
        else:
            a = np.load(path, allow_pickle=False)
    except DepthError:
        raise
    except Exception as e:
        raise DepthError("undecodable_depth", f"cannot read depth file {path}: {e}") from None
    a = np.squeeze(a)
    if a.ndim != 2 or a.dtype.kind not in "uif":
        # kind u/i/f: real numbers. Complex (whose imaginary part a cast drops), bool, timedelta and
        # datetime arrays are not depth, whatever numpy counts as a number.
        raise DepthError("undecodable_depth", f"depth file {path} holds a {a.dtype} array of shape {a.shape}; "
                         "depth must be a 2D array of real numbers (uint16, float)")
    return a


def configured_max_depth_m(config: Any) -> float:
    """``geometry.sensor.max_depth_m`` of an effective config; the default where it has none."""
    try:
        sensor = getattr(config["geometry"], "sensor", None)
    except KeyError:
        sensor = None
    value = getattr(sensor, "max_depth_m", None)
    return float(value) if value is not None else DEFAULT_MAX_DEPTH_M


def load_depth_m(path: Path, png_scale: float = 0.001, max_depth_m: float = DEFAULT_MAX_DEPTH_M) -> np.ndarray:
    """float32 metres, shape (H, W) of the file; NaN where there is no measurement (0, non-finite, or
    beyond ``max_depth_m``)."""
    d = read_depth_raw(Path(path)).astype(np.float32) * np.float32(depth_scale_of(Path(path), png_scale))
    with np.errstate(invalid="ignore"):
        d[~np.isfinite(d) | (d == 0) | (d > max_depth_m)] = np.nan
    return d


def check_depth(path: Path, width: int, height: int, png_scale: float,
                max_depth_m: float = DEFAULT_MAX_DEPTH_M) -> float:
    """Check a depth map against its image (size: the image's or a uniform scaling of it; sign; at least
    one measurement within ``max_depth_m``); returns its depth_scale. Raises DepthError."""
    a = read_depth_raw(path)
    # A uniformly scaled map (a sensor at a lower resolution) is fine: it sets the working resolution.
    dh, dw = a.shape
    if dh != round(height * dw / width):
        shape = "x".join(str(s) for s in a.shape[::-1])
        raise DepthError(
            "depth_size_mismatch",
            f"depth map {path.name} is {shape} but the image is {width}x{height} (not a uniform scaling of it)",
        )
    finite = np.isfinite(a)
    negative = int((a[finite] < 0).sum()) if a.dtype.kind == "f" or a.dtype.kind == "i" else 0
    if negative:
        raise DepthError("negative_depth", f"depth map {path.name} has {negative} negative values")
    measured = finite & (a != 0)
    if not measured.any():
        raise DepthError(
            "no_valid_depth", f"depth map {path.name} has no valid measurement (all 0 or non-finite)"
        )
    scale = depth_scale_of(path, png_scale)
    with np.errstate(over="ignore"):
        plausible = a[measured].astype(np.float64) * scale <= max_depth_m
    if not plausible.any():
        raise DepthError(
            "no_valid_depth",
            f"depth map {path.name} has no valid measurement: all {int(measured.sum())} measured values are "
            f"beyond {MAX_DEPTH_KEY} = {max_depth_m:g} m (largest {float(a[measured].max()) * scale:.3g} m)",
        )
    return scale
