"""Which GPUs this process may use, and which one a worker was given.

- :func:`visible_gpus`: the GPU ids this process sees: ``CUDA_VISIBLE_DEVICES`` when it is set (an
  empty value or ``-1``: none), else those ``nvidia-smi -L`` lists, else none. Nothing imports torch.
- :func:`assign_worker_gpu`: what the local executor runs in each of its GPU workers (one per visible
  GPU, chosen by worker index): ``CUDA_VISIBLE_DEVICES`` narrowed to that one GPU, so a torch model's
  ``cuda`` is it, and ``DATAGEN_GPU`` naming it for libraries that do not read that variable (Vulkan).
  Ray does the narrowing itself for an actor given a GPU.
- :func:`worker_gpu`: the GPU id a backend of this worker should use: ``DATAGEN_GPU``, else the first
  visible GPU, else None (the CPU).

Vulkan (ncnn) numbers devices its own way; the Vulkan loader lists discrete GPUs first in PCI bus
order, which is CUDA's order on machines of identical GPUs (``CUDA_DEVICE_ORDER=PCI_BUS_ID`` makes
it so on any machine).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from functools import cache

GPU_ENV = "DATAGEN_GPU"


def _parse(value: str) -> list[str]:
    ids = [v.strip() for v in value.split(",") if v.strip()]
    # CUDA stops at the first invalid id; -1 is the usual way to hide every GPU.
    out = []
    for v in ids:
        if v.startswith("-"):
            break
        out.append(v)
    return out


@cache
def _nvidia_smi_gpus() -> tuple[str, ...]:
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return ()
    try:
        res = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=20, check=False)
    except (OSError, subprocess.SubprocessError):
        return ()
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("GPU ")] if res.returncode == 0 else []
    return tuple(str(i) for i in range(len(lines)))


def visible_gpus() -> list[str]:
    """GPU ids this process may use (strings, as ``CUDA_VISIBLE_DEVICES`` holds them)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return _parse(env)
    return list(_nvidia_smi_gpus())


def assign_worker_gpu(gpu: str) -> None:
    """Give this (fresh) worker process the one GPU ``gpu``, before any model library is imported."""
    os.environ["CUDA_VISIBLE_DEVICES"] = gpu
    os.environ[GPU_ENV] = gpu


def worker_gpu() -> str | None:
    """The GPU id this worker's backends use, or None: the CPU."""
    given = os.environ.get(GPU_ENV)
    if given:
        return given
    gpus = visible_gpus()
    return gpus[0] if gpus else None
