"""Depth backend ``moge2``: MoGe-2 metric depth (the WildDet3D-Data pipeline's depth model).

MoGe-2's code comes from the ``dlr-moge`` package (module ``moge``; installed with ``--no-deps``, see
the Makefile); its weights from a local checkpoint, ``[geometry.moge2] checkpoint`` (the authors'
``model.pt``: a dict with ``model_config`` and ``model``, the state dict). Nothing is downloaded:
the checkpoint path must exist, or ``backends list`` says ``needs_checkpoint``.

Per batch of images: each RGB image is resized (area / bilinear) so that its long edge is
``input_long_edge`` px (1024, as in the paper); images of one size run as one batch through
``MoGeModel.infer`` on ``device`` (``auto``: the GPU when torch sees one, else the CPU; fp16 on the GPU
only). MoGe-2 returns a metric point map, its depth z (metres) and a validity mask; pixels outside the
mask (or with a non-finite or non-positive depth) become 0, "no value". The depth is resized (nearest
neighbour, so no invalid pixel bleeds into a valid one) to the working resolution: the super-resolved
image's size when stage ``superres`` made one (``ImageInput.work_wh``), else the original image
scaled to a long edge of at most ``working_long_edge``. MoGe-2's intrinsics are normalised (focal
over the image width / height, principal point at 0.5 with pixel centres at (i + 0.5) / W); the K it
implies at the working resolution, K = [[fx W, 0, cx W - 0.5], [0, fy H, cy H - 0.5], [0, 0, 1]], is
what the ``depth_model`` intrinsics backend answers with.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.models.base import DepthBackend, DepthOutput, ImageInput, gpu_resources, torch_device


class MoGe2Settings(Section):
    """MoGe-2 metric depth (dlr-moge, local checkpoint)."""

    checkpoint: str = Field("", description="local MoGe-2 checkpoint (model.pt of e.g. Ruicheng/moge-2-vitl-normal); "
                            "relative: to the workspace; never downloaded")
    input_long_edge: int = Field(1024, ge=64, description="the image is resized to this long edge (px) for the model")
    working_long_edge: int = Field(1024, ge=16, description="depth is kept at the image's size, at most this long "
                                   "(px): the working resolution")
    resolution_level: int = Field(9, ge=0, le=9, description="MoGe's token budget: 0 = fewest tokens, 9 = most")
    device: str = Field("auto", description="auto (cuda when available, else cpu) | cpu | cuda | cuda:N")
    precision: Literal["auto", "fp32", "fp16"] = Field("auto", description="auto = fp16 on a GPU, fp32 on the CPU")
    batch_size: int = Field(8, gt=0, description="images per model call (of one input size)")


def working_size(width: int, height: int, long_edge: int) -> tuple[int, int]:
    """(w, h) of an image of ``width`` x ``height`` scaled to a long edge of at most ``long_edge``."""
    s = min(1.0, long_edge / max(width, height))
    return max(1, round(width * s)), max(1, round(height * s))


def input_size(width: int, height: int, long_edge: int) -> tuple[int, int]:
    """(w, h) of the model input: the image scaled so that its long edge is ``long_edge``."""
    s = long_edge / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def intrinsics_px(K_norm: np.ndarray, width: int, height: int) -> np.ndarray:
    """MoGe's normalised intrinsics (3, 3) -> K (3, 3) px at ``width`` x ``height``, pixel centres at integers."""
    K = np.asarray(K_norm, dtype=np.float64)
    return np.array([[K[0, 0] * width, K[0, 1] * width, K[0, 2] * width - 0.5],
                     [0.0, K[1, 1] * height, K[1, 2] * height - 0.5],
                     [0.0, 0.0, 1.0]])


def depth_to_working(depth: np.ndarray, mask: np.ndarray | None, width: int, height: int) -> np.ndarray:
    """Model depth (h, w) m and validity mask -> (height, width) float32 m, 0 where invalid."""
    import cv2

    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    d = np.where(valid, d, 0.0).astype(np.float32)
    if d.shape != (height, width):
        d = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
    return d


def load_moge2(path: Path, device: str = "cpu") -> Any:
    """A ``moge.model.v2.MoGeModel`` from a local checkpoint, in eval mode on ``device``.

    The checkpoint is MoGe's own format (``{"model_config": ..., "model": state_dict}``); every weight
    of the model must be in it (MoGe's ``from_pretrained`` ignores missing keys, which would leave
    random weights in place unnoticed). A checkpoint without the metric scale head (MoGe-1) is refused.
    """
    import torch
    from moge.model.v2 import MoGeModel

    ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or "model_config" not in ckpt or "model" not in ckpt:
        raise ValueError(f"{path}: not a MoGe checkpoint (expected a dict with 'model_config' and 'model')")
    config = dict(ckpt["model_config"])
    if "scale_head" not in config:
        raise ValueError(f"{path}: a MoGe checkpoint without scale_head (MoGe-1?) predicts no metric scale; "
                         "use a MoGe-2 checkpoint")
    model = MoGeModel(**config)
    missing, unexpected = model.load_state_dict(ckpt["model"], strict=False)
    if missing:
        raise ValueError(f"{path}: the checkpoint lacks {len(missing)} weights of its own model_config "
                         f"(e.g. {missing[:3]})")
    if unexpected:
        raise ValueError(f"{path}: the checkpoint has {len(unexpected)} weights its model_config does not use "
                         f"(e.g. {unexpected[:3]})")
    return model.eval().to(device)


class MoGe2Depth(DepthBackend):
    name = "moge2"
    description = "MoGe-2 metric depth at 1024 long edge (dlr-moge, [geometry.moge2] checkpoint)"
    config_model = MoGe2Settings
    requires = ("torch", "moge", "utils3d", "huggingface_hub")
    checkpoint_keys = ("checkpoint",)
    needs_rgb = True
    holds_model = True

    model: Any
    device: str

    @classmethod
    def resources_for(cls, settings=None) -> Resources:
        return gpu_resources(settings)

    def setup(self, config: Config) -> None:
        super().setup(config)  # checks the package and the checkpoint, names what is missing

        s: MoGe2Settings = self.settings  # type: ignore[assignment]
        self.device = torch_device(s.device)
        self.model = load_moge2(self.local_path("checkpoint"), self.device)
        on_gpu = self.device.startswith("cuda")
        self.fp16 = s.precision == "fp16" or (s.precision == "auto" and on_gpu)

    def predict(self, images: list[ImageInput]) -> list[DepthOutput]:
        import cv2
        import torch

        s: MoGe2Settings = self.settings  # type: ignore[assignment]
        out: list[DepthOutput | None] = [None] * len(images)
        by_size: dict[tuple[int, int], list[int]] = {}
        for i, im in enumerate(images):
            if im.rgb is None:
                raise ValueError(f"{im.image_id}: the moge2 backend needs the image's pixels")
            h, w = im.rgb.shape[:2]
            by_size.setdefault(input_size(w, h, s.input_long_edge), []).append(i)
        for (iw, ih), idx in by_size.items():
            batch = []
            for i in idx:
                rgb = images[i].rgb
                interp = cv2.INTER_AREA if iw < rgb.shape[1] else cv2.INTER_LINEAR  # type: ignore[union-attr]
                batch.append(cv2.resize(rgb, (iw, ih), interpolation=interp))
            x = torch.from_numpy(np.stack(batch)).permute(0, 3, 1, 2).float().div(255.0).to(self.device)
            res = self.model.infer(x, resolution_level=s.resolution_level, use_fp16=self.fp16)
            depth = res["depth"].float().cpu().numpy()
            mask = res["mask"].cpu().numpy() if "mask" in res else None
            K_norm = res["intrinsics"].float().cpu().numpy()
            for j, i in enumerate(idx):
                row = images[i].row
                # The stage's working resolution (the SR image's) when it fixes one, else ours.
                ww, wh = images[i].work_wh or working_size(row["width"], row["height"], s.working_long_edge)
                d = depth_to_working(depth[j], None if mask is None else mask[j], ww, wh)
                out[i] = DepthOutput(d, intrinsics_px(K_norm[j], ww, wh))
        return out  # type: ignore[return-value]
