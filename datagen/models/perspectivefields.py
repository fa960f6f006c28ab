"""Gravity backend ``perspectivefields``: PerspectiveFields (Jin et al. 2023), the pipeline's roll/pitch model.

Its code (package ``perspective2d``, with detectron2 and mmcv) is not on the package index: install it
from the authors' repository (jinlinyi/PerspectiveFields); without it ``backends list`` says
``missing_dependency`` and the gravity list skips it. Weights: ``[geometry.perspectivefields]
checkpoint`` = one of the authors' ParamNet ``.pth`` files, and ``version`` its model-zoo name (which
picks the config), e.g. ``Paramnet-360Cities-edina-centered`` with ``paramnet_360cities_edina_rpf.pth``.
The authors' constructor fetches the weights by URL; here it is handed the local file instead, and a
version without ParamNet (no roll / pitch) is refused.

Pre-processing (as the authors' ``inference``): the image in the channel order of the model's
``INPUT.FORMAT``, resized bilinearly to ``DATALOADER.RESIZE`` (h, w), float32 CHW in 0-255 (the model
normalises). Post-processing: ``pred_roll`` and ``pred_pitch`` are degrees in the authors' convention,
in which a ray (x, y, 1) has world height y_w = x cos p sin r + y cos p cos r - sin p (y down), i.e.
gravity in the camera frame is (cos p sin r, cos p cos r, -sin p): pitch > 0 looks up and roll has
the opposite sign of ours, so g = gravity_from_roll_pitch(-roll, -pitch). The model gives no
confidence of its own: its answers carry ``confidence``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.geometry.gravity import gravity_from_roll_pitch
from datagen.models.base import GravityBackend, GravityOutput, ImageInput, gpu_resources, torch_device


class PerspectiveFieldsSettings(Section):
    """PerspectiveFields roll and pitch (perspective2d from the authors' repository, local checkpoint)."""

    checkpoint: str = Field("", description="local ParamNet .pth (relative: to the workspace); never downloaded")
    version: str = Field("Paramnet-360Cities-edina-centered", description="the authors' model-zoo name of that "
                         "checkpoint (picks its config)")
    device: str = Field("auto", description="auto (cuda when available, else cpu) | cpu | cuda | cuda:N")
    confidence: float = Field(0.8, ge=0, le=1, description="confidence of its answers (the model gives none)")
    batch_size: int = Field(8, gt=0, description="images per model call")


def perspectivefields_input(rgb: np.ndarray, resize_hw: tuple[int, int], input_format: str) -> dict[str, Any]:
    """(H, W, 3) uint8 RGB -> the authors' input dict: ``image`` (3, h, w) float32 0-255 in ``input_format``
    channel order at ``resize_hw``, ``height`` / ``width`` of the original."""
    import torch
    from PIL import Image

    img = rgb if input_format.upper() == "RGB" else rgb[:, :, ::-1]
    h, w = int(resize_hw[0]), int(resize_hw[1])
    im = np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize((w, h), Image.Resampling.BILINEAR))
    return {"image": torch.as_tensor(im.astype(np.float32).transpose(2, 0, 1)), "height": rgb.shape[0],
            "width": rgb.shape[1]}


def gravity_from_perspectivefields(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """The authors' roll and pitch (degrees) -> gravity (3,) unit, down, in our camera frame."""
    return gravity_from_roll_pitch(-np.deg2rad(roll_deg), -np.deg2rad(pitch_deg))


def roll_pitch_of(results: list[dict[str, Any]], i: int) -> tuple[float, float]:
    """Roll and pitch (degrees) of image ``i`` of a batched forward: the authors put the batch's camera
    parameters, (B,) tensors, into the first result only."""
    r = results[i] if "pred_roll" in results[i] else results[0]
    roll, pitch = r["pred_roll"], r["pred_pitch"]
    j = i if r is results[0] and np.size(_np(roll)) > 1 else 0
    return float(np.ravel(_np(roll))[j]), float(np.ravel(_np(pitch))[j])


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


@contextlib.contextmanager
def _local_weights(path: str) -> Iterator[None]:
    """While the authors' constructor runs, its by-URL weight fetch reads the local file instead."""
    import torch

    real = torch.hub.load_state_dict_from_url

    def local(url: str, *a: Any, **kw: Any) -> Any:
        return torch.load(path, map_location="cpu", weights_only=False)

    torch.hub.load_state_dict_from_url = local  # type: ignore[assignment]
    try:
        yield
    finally:
        torch.hub.load_state_dict_from_url = real  # type: ignore[assignment]


class PerspectiveFieldsGravity(GravityBackend):
    name = "perspectivefields"
    description = "PerspectiveFields roll/pitch (perspective2d from the authors' repository, local checkpoint)"
    config_model = PerspectiveFieldsSettings
    requires = ("torch", "perspective2d")
    checkpoint_keys = ("checkpoint",)
    needs_rgb = True
    holds_model = True

    model: Any

    @classmethod
    def resources_for(cls, settings=None) -> Resources:
        return gpu_resources(settings)

    def setup(self, config: Config) -> None:
        super().setup(config)
        import torch
        from perspective2d import perspectivefields as pf

        s: PerspectiveFieldsSettings = self.settings  # type: ignore[assignment]
        if s.version not in pf.model_zoo or not pf.model_zoo[s.version].get("param"):
            known = [k for k, v in pf.model_zoo.items() if v.get("param")]
            raise ValueError(f"[geometry.perspectivefields] version {s.version!r}: not a ParamNet version "
                             f"(roll / pitch); known: {known}")
        path = str(self.local_path("checkpoint"))
        with _local_weights(path):
            model = pf.PerspectiveFields(s.version)
        state = torch.load(path, map_location="cpu", weights_only=False)
        state = state.get("model", state) if isinstance(state, dict) else state
        missing, _ = model.load_state_dict(state, strict=False)
        if any(k.startswith("param_net") for k in missing):
            raise ValueError(f"{path}: no ParamNet weights for {s.version!r} ({len(missing)} missing)")
        self.device = torch_device(s.device)
        self.model = model.eval().to(self.device)

    def forward(self, inputs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        import torch

        with torch.no_grad():
            return self.model.forward(inputs)

    def estimate(self, images: list[ImageInput], depth_m, K_px, rngs) -> list[GravityOutput]:
        s: PerspectiveFieldsSettings = self.settings  # type: ignore[assignment]
        if not images:
            return []
        cfg = self.model.cfg
        inputs = []
        for im in images:
            if im.rgb is None:
                raise ValueError(f"{im.image_id}: the perspectivefields backend needs the image's pixels")
            inputs.append(perspectivefields_input(im.rgb, tuple(cfg.DATALOADER.RESIZE), cfg.INPUT.FORMAT))
        results = self.forward(inputs)
        out = []
        for i in range(len(images)):
            roll, pitch = roll_pitch_of(results, i)
            out.append(GravityOutput(gravity_from_perspectivefields(roll, pitch), s.confidence,
                                     diagnostics={"roll_deg": roll, "pitch_deg": pitch}))
        return out
