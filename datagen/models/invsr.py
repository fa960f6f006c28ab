"""Super-resolution backend ``invsr``: InvSR, the diffusion SR of the WildDet3D-Data paper (Yue et al.,
"Arbitrary-steps Image Super-resolution via Diffusion Inversion", CVPR 2025), x4.

InvSR's code is not on the package index: it is the authors' repository (``sampler_invsr.py``,
``utils/``, ``configs/``) plus their fork of ``diffusers`` (``src/diffusers``, with
``StableDiffusionInvEnhancePipeline`` and the noise predictor). Set ``[superres.invsr] code_dir`` to a
local checkout and install its diffusers (``pip install -e <code_dir>``); the weights are local too:
``sd_turbo`` (a folder holding stabilityai/sd-turbo in diffusers' layout) and ``noise_predictor``
(``noise_predictor_sd_turbo_v5.pth``). Nothing is downloaded (Hugging Face is set offline while it
loads). ``backends list`` says which of these is missing.

Loading is the authors' ``inference_invsr.py`` with their ``configs/sample-sd-turbo.yaml``: the
timesteps of ``num_steps`` (1: [200]), the chopping patch size and batch, tiled VAE, color fix.
Their sampler moves the model to CUDA unconditionally, so this backend needs a GPU.

Pre-processing: RGB uint8 -> float32 in [0, 1], (B, 3, H, W), images of one size per batch (as their
``imread(..., dtype='float32')`` + ``img2tensor``). Post-processing: their output (B, 4H, 4W, 3) float
in [0, 1] -> uint8 by rounding (their ``img_as_ubyte``), then resampled to the stage's size.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.models.base import BackendState, BackendStatus, SuperResBackend, gpu_resources
from datagen.models.superres import resample_to

# The authors' inference_invsr.py: timesteps per number of steps.
TIMESTEPS = {1: [200], 2: [200, 100], 3: [200, 100, 50], 4: [200, 150, 100, 50], 5: [250, 200, 150, 100, 50]}
CONFIG_FILE = "configs/sample-sd-turbo.yaml"
INSTALL_HINT = "InvSR's diffusers fork: pip install -e <a checkout of the InvSR repository>"


class InvSRSettings(Section):
    """InvSR diffusion super-resolution (the authors' code and weights, all local)."""

    code_dir: str = Field("", description="local checkout of the InvSR repository (sampler_invsr.py, configs/); "
                          "relative: to the workspace")
    sd_turbo: str = Field("", description="local folder of stabilityai/sd-turbo (diffusers layout); never downloaded")
    noise_predictor: str = Field("", description="local noise_predictor_sd_turbo_v5.pth; never downloaded")
    num_steps: int = Field(1, ge=1, le=5, description="inversion steps (1: timestep 200, the authors' default)")
    chopping_size: int = Field(128, ge=64, description="input patch size (px) of the chopped sampling")
    chopping_bs: int = Field(8, gt=0, description="patches per sampler call (one image at a time)")
    color_fix: Literal["", "wavelet", "ycbcr"] = Field("", description="the authors' colour-shift fix (empty: none)")
    tiled_vae: bool = Field(True, description="tiled VAE (bounds GPU memory on large images)")
    batch_size: int = Field(1, gt=0, description="images of one size per sampler call")
    device: str = Field("cuda", description="cuda (the authors' sampler runs on CUDA only)")


def invsr_input(images: list[np.ndarray]) -> np.ndarray:
    """(H, W, 3) uint8 RGB images of one size -> (B, 3, H, W) float32 in [0, 1]."""
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise ValueError(f"invsr_input: one batch holds images of one size, got {sorted(shapes)}")
    return np.ascontiguousarray(np.stack(images).astype(np.float32).transpose(0, 3, 1, 2) / 255.0)


def invsr_output(res: np.ndarray, sizes: list[tuple[int, int]]) -> list[np.ndarray]:
    """The sampler's (B, sf H, sf W, 3) float output in [0, 1] -> uint8 RGB images, each resampled to its
    (w, h) of ``sizes``."""
    a = np.asarray(res, dtype=np.float32)
    if a.ndim != 4 or a.shape[-1] != 3 or a.shape[0] != len(sizes):
        raise ValueError(f"invsr_output: expected ({len(sizes)}, H, W, 3) sampler output, got {a.shape}")
    u8 = np.rint(np.clip(np.nan_to_num(a, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
    return [resample_to(np.ascontiguousarray(u8[i]), size) for i, size in enumerate(sizes)]


def invsr_configs(code_dir: Path, sd_turbo: Path, noise_predictor: Path, s: InvSRSettings) -> Any:
    """The authors' sampling config (``configs/sample-sd-turbo.yaml``) pointed at the local weights, as their
    ``inference_invsr.get_configs`` sets it up."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(str(code_dir / CONFIG_FILE))
    cfg.timesteps = TIMESTEPS[s.num_steps]
    cfg.sd_pipe.params.pretrained_model_name_or_path = str(sd_turbo)
    cfg.sd_pipe.params.cache_dir = str(sd_turbo)
    cfg.sd_pipe.params.local_files_only = True
    cfg.model_start.ckpt_path = str(noise_predictor)
    cfg.bs = s.batch_size
    cfg.tiled_vae = s.tiled_vae
    cfg.color_fix = s.color_fix
    cfg.basesr.chopping.pch_size = s.chopping_size
    cfg.basesr.chopping.extra_bs = 1 if s.batch_size > 1 else s.chopping_bs
    return cfg


@contextmanager
def _offline() -> Any:
    saved = {k: os.environ.get(k) for k in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")}
    os.environ.update({k: "1" for k in saved})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class InvSRSuperRes(SuperResBackend):
    name = "invsr"
    description = "InvSR diffusion super-resolution x4 (paper; the authors' code and weights, local; CUDA)"
    config_model = InvSRSettings
    requires = ("torch", "diffusers", "omegaconf", "loguru")
    checkpoint_keys = ("code_dir", "sd_turbo", "noise_predictor")
    holds_model = True
    scale: ClassVar[int | None] = 4

    sampler: Any

    @classmethod
    def status(cls, settings=None, root: Path | None = None) -> BackendStatus:
        st = super().status(settings, root)
        if st.state is BackendState.missing_dependency and st.detail == "diffusers":
            return BackendStatus(st.state, f"diffusers ({INSTALL_HINT})")
        return st

    @classmethod
    def resources_for(cls, settings=None) -> Resources:
        return gpu_resources(settings)

    def setup(self, config: Config) -> None:
        super().setup(config)  # names the missing package or local path
        import torch

        s: InvSRSettings = self.settings  # type: ignore[assignment]
        if not torch.cuda.is_available():
            raise RuntimeError("superres backend 'invsr' needs a CUDA GPU (the authors' sampler runs on CUDA only)")
        import diffusers

        if not hasattr(diffusers, "StableDiffusionInvEnhancePipeline"):
            raise RuntimeError(f"superres backend 'invsr': the installed diffusers ({diffusers.__file__}) is not "
                               f"InvSR's fork ({INSTALL_HINT})")
        code_dir = self.local_path("code_dir")
        if not (code_dir / "sampler_invsr.py").exists() or not (code_dir / CONFIG_FILE).exists():
            raise RuntimeError(f"superres.invsr.code_dir = {code_dir}: not a checkout of the InvSR repository "
                               f"(no sampler_invsr.py or {CONFIG_FILE})")
        if str(code_dir) not in sys.path:
            sys.path.insert(0, str(code_dir))  # their modules (sampler_invsr, utils, datapipe) are top-level
        from sampler_invsr import InvSamplerSR

        cfg = invsr_configs(code_dir, self.local_path("sd_turbo"), self.local_path("noise_predictor"), s)
        with _offline():
            self.sampler = InvSamplerSR(cfg)
        self.sf = int(cfg.basesr.sf)
        self.device = "cuda"

    def sample(self, x: np.ndarray) -> np.ndarray:
        """(B, 3, H, W) float32 in [0, 1] -> (B, sf H, sf W, 3) float in [0, 1] (the authors' ``sample_func``)."""
        import torch

        return self.sampler.sample_func(torch.from_numpy(x).cuda())

    def upscale(self, images: list[np.ndarray], sizes: list[tuple[int, int]]) -> list[np.ndarray]:
        out: list[np.ndarray | None] = [None] * len(images)
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i, im in enumerate(images):
            by_shape.setdefault(im.shape, []).append(i)
        for (h, w, _), idx in by_shape.items():
            res = np.asarray(self.sample(invsr_input([images[i] for i in idx])))
            if res.shape[1:3] != (h * self.sf, w * self.sf):
                raise RuntimeError(f"invsr returned {res.shape} for {len(idx)} images of {w}x{h} (x{self.sf})")
            for i, sr in zip(idx, invsr_output(res, [sizes[i] for i in idx]), strict=True):
                out[i] = sr
        return out  # type: ignore[return-value]
