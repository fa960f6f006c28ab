"""Super-resolution before geometry: the paper's 4x SR "to increase spatial detail for downstream point
cloud generation".

Per image, the SR image has ``factor`` times the pixels along each side, capped so that its long edge
is at most ``max_long_edge`` (the depth model reads 1024 px along the long edge: more would be thrown
away again); an image whose long edge already reaches the cap gets none. The output size is
(round(W s), round(H s)) and the row records the exact scales sx = w / W, sy = h / H.

The SR image becomes the image's working resolution: the geometry stage reads it (pixel models see its
detail), depth is given at its size, K is scaled by (sx, sy) and the contexts rescale boxes and masks
by the same (pixel-centre convention, :mod:`datagen.geometry.camera`). 3D boxes are metric, so they do
not change; exports map K back to the original image (``datagen.export.omni3d.original_Ks``) and keep
its 2D boxes.

Backends (``datagen backends list``, kind ``superres``): ``none``, ``lanczos``, ``realesrgan``, ``invsr``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field, field_validator

from datagen.config import Section
from datagen.engine.contract import GroupOutput, ItemError, error_of
from datagen.lifting.pixels import encode_png, load_rgb
from datagen.models.base import SuperResBackend, in_batches
from datagen.models.superres import check_sr_output
from datagen.store import Workspace
from schemas import SuperResRow

NONE = "none"


class SuperResConfig(Section):
    """Super-resolution of each image before geometry (its output is the working resolution)."""

    backend: str = Field(NONE, description="superres backend (see `datagen backends list`): none | lanczos | "
                         "realesrgan (Real-ESRGAN x4plus, the wheel's weights) | invsr (the paper's diffusion SR)")
    factor: int = Field(4, ge=1, le=16, description="SR image side / original side (before the max_long_edge cap)")
    max_long_edge: int = Field(1024, ge=0, description="the SR image's long edge at most this (px; 0 = no cap), so "
                               "the depth model's 1024 px input gains detail without waste; an image already this "
                               "long gets no SR image")
    tilesize: int = Field(256, ge=32, description="a tiled model backend (realesrgan) upscales tiles of this many "
                          "input px a side, so memory stays bounded on large images")
    batch_size: int = Field(8, gt=0, description="images per work group (read, upscaled and written together); a "
                            "backend's own batch_size ([superres.<name>]) cuts its model calls")

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, v: str) -> str:
        from datagen.models.registry import backends

        known = backends("superres")
        if v != NONE and v not in known:
            raise ValueError(f"superres.backend: unknown superres backend {v!r}; known: {', '.join(known) or NONE}")
        return v


def sr_size(width: int, height: int, factor: int, max_long_edge: int) -> tuple[int, int] | None:
    """(w, h) of the SR image of a ``width`` x ``height`` image, or None when it gets none (factor 1, or
    its long edge already at ``max_long_edge``)."""
    s = float(factor)
    if max_long_edge:
        s = min(s, max_long_edge / max(width, height))
    if s <= 1.0:
        return None
    size = max(1, round(width * s)), max(1, round(height * s))
    return None if size == (width, height) else size


def _row(image: dict[str, Any], backend: str, size: tuple[int, int], artifact: str | None,
         skipped: str | None) -> SuperResRow:
    w, h = size
    return SuperResRow(image_id=image["image_id"], shard=image["shard"], backend=backend, sr_artifact=artifact,
                       sr_width=w, sr_height=h, scale_x=w / image["width"], scale_y=h / image["height"],
                       skipped=skipped)


def _upscale_each(backend: SuperResBackend, rgbs: list[np.ndarray], sizes: list[tuple[int, int]],
                  ids: list[str]) -> list[np.ndarray | ItemError]:
    """The backend's outputs in its own batches; a batch that fails is retried image by image, so one
    bad image fails alone."""
    out: list[np.ndarray | ItemError] = []
    for idx in in_batches(list(range(len(rgbs))), backend.batch_size):
        try:
            res = backend.upscale([rgbs[i] for i in idx], [sizes[i] for i in idx])
            if len(res) != len(idx):
                raise RuntimeError(f"superres backend {backend.name!r} returned {len(res)} images for {len(idx)}")
            checked = [check_sr_output(r, sizes[i], ids[i]) for r, i in zip(res, idx, strict=True)]
            out.extend(checked)
            continue
        except Exception as batch_error:  # noqa: BLE001
            if len(idx) == 1:
                out.append(error_of(ids[idx[0]], batch_error))
                continue
        for i in idx:
            try:
                out.append(check_sr_output(backend.upscale([rgbs[i]], [sizes[i]])[0], sizes[i], ids[i]))
            except Exception as e:  # noqa: BLE001
                out.append(error_of(ids[i], e))
    return out


def superres_batch(ws: Workspace, images: list[dict[str, Any]], cfg: SuperResConfig,
                   backend: SuperResBackend | None) -> GroupOutput:
    """The ``superres`` rows of a batch of ``images`` rows; ``backend`` None is ``none`` (no pixels read).
    An image that cannot be read or upscaled becomes an error item and the others go on."""
    out = GroupOutput()
    todo: list[tuple[dict[str, Any], tuple[int, int]]] = []
    for im in images:
        orig = (im["width"], im["height"])
        if backend is None:
            out.rows.append(_row(im, NONE, orig, None, "superres.backend = none"))
            continue
        size = sr_size(im["width"], im["height"], cfg.factor, cfg.max_long_edge)
        if size is None:
            why = ("superres.factor = 1" if cfg.factor == 1 else
                   f"long edge {max(orig)} px >= superres.max_long_edge {cfg.max_long_edge}")
            out.rows.append(_row(im, cfg.backend, orig, None, why))
            continue
        todo.append((im, size))
    if not todo:
        return out
    loaded: list[tuple[dict[str, Any], tuple[int, int], np.ndarray]] = []
    for im, size in todo:
        try:
            loaded.append((im, size, load_rgb(im)))
        except Exception as e:  # noqa: BLE001
            out.errors.append(error_of(im["image_id"], e))
    results = _upscale_each(backend, [x[2] for x in loaded], [x[1] for x in loaded],  # type: ignore[union-attr]
                            [x[0]["image_id"] for x in loaded])
    for (im, size, _), res in zip(loaded, results, strict=True):
        if isinstance(res, ItemError):
            out.errors.append(res)
            continue
        artifact = ws.write_artifact("superres", encode_png(res), ".png")
        out.rows.append(_row(im, cfg.backend, size, artifact, None))
    return out
