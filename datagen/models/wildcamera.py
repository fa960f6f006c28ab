"""Intrinsics backend ``wildcamera``: WildCamera (Zhu et al. 2023), the pipeline's intrinsics model.

Its code is not on the package index: clone the authors' repository (ShngJZ/WildCamera) and put it on
``PYTHONPATH`` so that ``WildCamera.newcrfs.newcrf_incidencefield`` imports (with its own ``tools``
package and dependencies); without it ``backends list`` says ``missing_dependency`` and the
intrinsics list skips it. Weights: ``[geometry.wildcamera] checkpoint`` = the authors'
``wild_camera_all.pth`` (a state dict of ``NEWCRFIF(version="large07")``), never downloaded.

Pre-processing (as the authors' ``inference``): the RGB image resized bilinearly to 640 x 480, scaled
to [0, 1] and normalised with the ImageNet mean and std. The network predicts an *incidence field*
(3, 480, 640): per pixel the unit ray K⁻¹ (x, y, 1), with the authors' pixel centres at (i + 0.5).
Post-processing (ours, in place of their RANSAC): per axis a robust least-squares line x = f · (r_x /
r_z) + c over every pixel (three rounds, dropping pixels whose ray ratio is off by more than
``inlier_tol``), so K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] at 640 x 480 in their convention, shifted
by -0.5 px to ours and rescaled to the original image. Confidence: the share of pixels that fit both
axes within ``inlier_tol``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.geometry.camera import scale_intrinsics
from datagen.models.base import ImageInput, IntrinsicsBackend, IntrinsicsOutput, gpu_resources, torch_device

INPUT_WH = (640, 480)
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


class WildCameraSettings(Section):
    """WildCamera intrinsics (the authors' code on PYTHONPATH, local checkpoint)."""

    checkpoint: str = Field("", description="local wild_camera_all.pth (relative: to the workspace); never downloaded")
    device: str = Field("auto", description="auto (cuda when available, else cpu) | cpu | cuda | cuda:N")
    inlier_tol: float = Field(0.02, gt=0, description="ray-ratio tolerance of a pixel that fits the K (the "
                              "authors' RANSAC threshold)")
    batch_size: int = Field(8, gt=0, description="images per model call")


def wildcamera_input(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, 480, 640) float32, ImageNet-normalised, as the authors' inference."""
    from PIL import Image

    im = Image.fromarray(rgb).resize(INPUT_WH, Image.Resampling.BILINEAR)
    x = np.asarray(im, dtype=np.float32) / 255.0
    return ((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1).copy()


def intrinsics_from_incidence(incidence: np.ndarray, inlier_tol: float = 0.02) -> tuple[np.ndarray, float]:
    """Incidence field (3, h, w) (unit rays, the authors' pixel centres at i + 0.5) -> (K (3, 3) px at
    w x h with pixel centres at integers, the share of pixels that fit it)."""
    inc = np.asarray(incidence, dtype=np.float64)
    _, h, w = inc.shape
    z = inc[2]
    ok = np.isfinite(inc).all(axis=0) & (z > 1e-6)
    rx = np.where(ok, inc[0] / np.where(ok, z, 1.0), 0.0)
    ry = np.where(ok, inc[1] / np.where(ok, z, 1.0), 0.0)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    params, fits = [], []
    for axis, (r, x) in enumerate(((rx, u), (ry, v))):
        # A robust start: the median ray ratio of each column (x) or row (y) against its pixel coordinate.
        rm = np.where(ok, r, np.nan)
        med = np.nanmedian(rm, axis=0 if axis == 0 else 1)
        coord = (np.arange(w) if axis == 0 else np.arange(h)) + 0.5
        good = np.isfinite(med)
        if good.sum() < 2:
            return np.zeros((3, 3)), 0.0
        f, c = np.polyfit(med[good], coord[good], 1)
        use = ok & (np.abs(r - (x - c) / f) < inlier_tol) if f > 0 else ok
        for _ in range(3):
            if use.sum() < 2:
                break
            A = np.stack([r[use], np.ones(int(use.sum()))], 1)
            f, c = np.linalg.lstsq(A, x[use], rcond=None)[0]
            if f <= 0:
                break
            use = ok & (np.abs(r - (x - c) / f) < inlier_tol)
        params.append((f, c))
        fits.append(use)
    (fx, cx), (fy, cy) = params
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    share = float(np.mean(fits[0] & fits[1])) if fx > 0 and fy > 0 else 0.0
    return K, share


class WildCameraIntrinsics(IntrinsicsBackend):
    name = "wildcamera"
    description = "WildCamera intrinsics (authors' code on PYTHONPATH, [geometry.wildcamera] checkpoint)"
    config_model = WildCameraSettings
    requires = ("torch", "WildCamera")
    checkpoint_keys = ("checkpoint",)
    needs_rgb = True
    holds_model = True

    model: Any
    device: str

    @classmethod
    def resources_for(cls, settings=None) -> Resources:
        return gpu_resources(settings)

    def setup(self, config: Config) -> None:
        super().setup(config)
        import torch
        from WildCamera.newcrfs.newcrf_incidencefield import NEWCRFIF

        s: WildCameraSettings = self.settings  # type: ignore[assignment]
        path = str(self.local_path("checkpoint"))
        self.device = torch_device(s.device)
        model = NEWCRFIF(version="large07", pretrained=None)
        model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True), strict=True)
        self.model = model.eval().to(self.device)

    def incidence(self, batch: np.ndarray) -> np.ndarray:
        """(B, 3, 480, 640) normalised inputs -> (B, 3, 480, 640) incidence fields."""
        import torch

        with torch.no_grad():
            x = torch.from_numpy(batch).to(self.device)
            return self.model(x).float().cpu().numpy()

    def estimate(self, images: list[ImageInput]) -> list[IntrinsicsOutput]:
        s: WildCameraSettings = self.settings  # type: ignore[assignment]
        for im in images:
            if im.rgb is None:
                raise ValueError(f"{im.image_id}: the wildcamera backend needs the image's pixels")
        if not images:
            return []
        fields = self.incidence(np.stack([wildcamera_input(im.rgb) for im in images]))  # type: ignore[arg-type]
        out = []
        for im, inc in zip(images, fields, strict=True):
            K, share = intrinsics_from_incidence(inc, s.inlier_tol)
            if not (K[0, 0] > 0 and K[1, 1] > 0):
                out.append(IntrinsicsOutput(None, 0.0))
                continue
            _, h, w = inc.shape
            out.append(IntrinsicsOutput(scale_intrinsics(K, im.row["width"] / w, im.row["height"] / h), share))
        return out
