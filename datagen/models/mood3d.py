"""Generator ``3dmood``: 3D-MOOD's open-vocabulary 3D detections matched to our 2D annotations.

The paper (WildDet3D-Data, multi-model candidate generation): "3D-MOOD: Runs open-vocabulary
text-based detection and matches predictions to ground-truth 2D boxes via IoU." (human rejection
25.7%, selection share 3.8%).

The model code is cvg/3D-MOOD's ``opendet3d`` package on vis4d; it is not on the package index
(``vis4d`` is, ``opendet3d`` is not), so ``datagen backends list`` says ``missing_dependency`` until
it is installed from its repository; its checkpoint (``gdino3d_swin-b_120e_omni3d_*.pt``) is named by
``[candidates.3dmood] checkpoint`` and never downloaded.

Per image:

1. Inputs: the original image, the text prompts (the distinct categories of the image's objects,
   in name order; prediction class i is prompt i) and our K in pixels of the original image, so the
   predictions come back in our camera. 3D-MOOD's own transforms then resize to 800 x 1333, normalise
   and centre-pad (as its demo does).
2. Output per image: 2D boxes (P, 4) XYXY px of the original image, 3D boxes (P, 10) = (x, y, z, w,
   l, h, qw, qx, qy, qz) in the OpenCV camera (vis4d's convention: local x spans l, y spans h, z
   spans w: Omni3D's, so (W, H, L) = (w, h, l) and R = R(q)), scores (P,) and class ids (P,).
3. Matching (ours: the paper gives no threshold): predictions with score >= ``score_threshold``
   are assigned to the image's annotations by Hungarian matching on 2D IoU, one prediction per
   annotation, pairs below ``match_iou`` (default 0.5) refused and, with ``same_category``, only a
   prediction of the annotation's own prompt (:func:`datagen.lifting.matching.match_by_iou`).
   Unmatched annotations get no 3dmood candidate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.geometry.boxes import quat_to_matrix
from datagen.lifting.context import ImageContext, ObjectTarget
from datagen.lifting.matching import match_by_iou
from datagen.lifting.ransac_pca import FitResult
from datagen.models.base import CandidateGenerator
from datagen.models.model_inputs import load_rgb, original_box, original_K, to_numpy

__all__ = ["Mood3dConfig", "Mood3dGenerator", "match_detections", "mood3d_boxes", "text_prompts"]


class Mood3dConfig(Section):
    """3D-MOOD (cvg/3D-MOOD's opendet3d): checkpoint, backbone, and how detections become candidates."""

    checkpoint: str = Field("", description="3D-MOOD checkpoint .pt (absolute, or relative to the workspace); "
                            "never downloaded")
    backbone: str = Field("swin-b", description="the checkpoint's backbone: swin-b (the released "
                          "gdino3d_swin-b_120e_omni3d checkpoint; the only layout built here)")
    device: str = Field("cuda", description="torch device")
    score_threshold: float = Field(0.1, ge=0.0, le=1.0, description="detections scoring below this are ignored")
    max_per_image: int = Field(100, gt=0, description="detections kept per image (class-agnostic NMS first)")
    match_iou: float = Field(0.5, gt=0.0, le=1.0, description="(ours) a detection matches an annotation when "
                             "their 2D IoU is at least this (Hungarian, one detection per annotation)")
    same_category: bool = Field(True, description="(ours) a detection only matches annotations of its prompt's "
                                "category")


def text_prompts(objects: list[ObjectTarget]) -> list[str]:
    """The image's distinct category names, sorted: 3D-MOOD's class i is prompt i."""
    return sorted({t.obj["category_id"] for t in objects})


def mood3d_boxes(boxes3d: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D-MOOD boxes (P, 10) = (x, y, z, w, l, h, qw, qx, qy, qz), OpenCV camera -> centre (P, 3) m,
    dimensions (P, 3) = (W, H, L), R (P, 3, 3) in our convention (the same camera frame)."""
    b = to_numpy(boxes3d).reshape(-1, 10)
    return b[:, :3], b[:, [3, 5, 4]], quat_to_matrix(b[:, 6:10])


def match_detections(boxes2d: Any, scores: Any, class_ids: Any, prompts: list[str], objects: list[ObjectTarget],
                     cfg: Mood3dConfig) -> dict[int, tuple[int, float]]:
    """object index -> (detection index, 2D IoU) for the detections that match an annotation."""
    b2 = to_numpy(boxes2d).reshape(-1, 4)
    sc = to_numpy(scores).reshape(-1)
    cls = to_numpy(class_ids).reshape(-1).astype(np.int64)
    keep = np.flatnonzero(sc >= cfg.score_threshold)
    gt = np.array([original_box(t.obj) for t in objects]).reshape(-1, 4)
    allowed = None
    if cfg.same_category:
        det_cat = np.array([prompts[c] if 0 <= c < len(prompts) else "" for c in cls[keep]], dtype=object)
        obj_cat = np.array([t.obj["category_id"] for t in objects], dtype=object)
        allowed = det_cat[:, None] == obj_cat[None, :]
    return {g: (int(keep[p]), iou) for p, g, iou in match_by_iou(b2[keep], gt, cfg.match_iou, allowed)}


class Mood3dGenerator(CandidateGenerator):
    name = "3dmood"
    description = "3D-MOOD open-vocabulary 3D detection matched to the 2D boxes by IoU (paper)"
    config_model = Mood3dConfig
    resources = Resources(cpus=2.0, gpus=1.0, memory_gb=16.0)
    requires = ("opendet3d", "vis4d", "torch")
    checkpoint_keys = ("checkpoint",)

    model: Any = None

    def setup(self, config: Config) -> None:
        super().setup(config)
        self.model = _load_model(self.settings, self.ws.root if self.ws is not None else None)

    def fit_image(self, image: ImageContext, objects: list[ObjectTarget]) -> list[FitResult | None]:
        if self.model is None:
            raise RuntimeError("3dmood: setup() has not loaded the model")
        prompts = text_prompts(objects)
        out = self.model.predict(load_rgb(image), original_K(image), prompts)
        return self.fits_of_output(out, prompts, objects)

    def fits_of_output(self, out: dict[str, Any], prompts: list[str], objects: list[ObjectTarget]
                       ) -> list[FitResult | None]:
        """Model output (``boxes``, ``boxes3d``, ``scores``, ``class_ids`` of one image) -> one box or None
        per object."""
        centres, dims, Rs = mood3d_boxes(out["boxes3d"])
        scores = to_numpy(out["scores"]).reshape(-1)
        matched = match_detections(out["boxes"], scores, out["class_ids"], prompts, objects, self.settings)
        fits: list[FitResult | None] = []
        for i in range(len(objects)):
            if i not in matched:
                fits.append(None)
                continue
            k, iou = matched[i]
            fits.append(FitResult(center=centres[k], dimensions=dims[k], R=Rs[k],
                                  diagnostics={"score": float(scores[k]), "match_iou2d": float(iou)}))
        return fits


class _Mood3dRunner:
    """3D-MOOD's inference as its demo runs it (opendet3d + vis4d), one image at a time."""

    def __init__(self, cfg: Mood3dConfig, checkpoint: str):
        import torch
        from vis4d.common.ckpt import load_model_checkpoint

        self.torch = torch
        self.device = cfg.device if torch.cuda.is_available() or not cfg.device.startswith("cuda") else "cpu"
        self.model = _build_gdino3d(cfg).to(self.device)
        load_model_checkpoint(self.model, weights=checkpoint, rev_keys=[(r"^model\.", ""), (r"^module\.", "")])
        self.model.eval()

    def predict(self, rgb: np.ndarray, K: np.ndarray, prompts: list[str]) -> dict[str, Any]:
        from opendet3d.data.transforms.pad import CenterPadImages, CenterPadIntrinsics
        from opendet3d.data.transforms.resize import GenResizeParameters
        from vis4d.data.transforms.base import compose
        from vis4d.data.transforms.normalize import NormalizeImages
        from vis4d.data.transforms.resize import ResizeImages, ResizeIntrinsics
        from vis4d.data.transforms.to_tensor import ToTensor

        images = rgb.astype(np.float32)[None]
        hw = (rgb.shape[0], rgb.shape[1])
        data = {"images": images, "original_images": images, "input_hw": hw, "original_hw": hw,
                "intrinsics": K.astype(np.float32), "original_intrinsics": K.astype(np.float32)}
        tf = compose(transforms=[GenResizeParameters(shape=(800, 1333)), ResizeImages(), ResizeIntrinsics(),
                                 NormalizeImages(), CenterPadImages(stride=1, shape=(800, 1333), update_input_hw=True),
                                 CenterPadIntrinsics()])
        data = ToTensor()([tf([data])[0]])[0]
        with self.torch.no_grad():
            boxes, boxes3d, scores, class_ids, _, _ = self.model(
                images=data["images"].to(self.device), input_hw=[data["input_hw"]], original_hw=[data["original_hw"]],
                intrinsics=data["intrinsics"].to(self.device)[None], padding=[data["padding"]], input_texts=[prompts])
        return {"boxes": boxes[0], "boxes3d": boxes3d[0], "scores": scores[0], "class_ids": class_ids[0]}


def _build_gdino3d(cfg: Mood3dConfig):
    """3D-MOOD's GroundingDINO3D with the Swin-B backbone, laid out as its demo script does."""
    from opendet3d.model.detect3d.grounding_dino_3d import GroundingDINO3D
    from opendet3d.op.base.swin import SwinTransformer
    from opendet3d.op.detect3d.grounding_dino_3d import (
        GroundingDINO3DCoder,
        GroundingDINO3DHead,
        RoI2Det3D,
        UniDepthHead,
    )
    from opendet3d.op.fpp.channel_mapper import ChannelMapper
    from vis4d.op.fpp.fpn import FPN

    if cfg.backbone != "swin-b":
        raise NotImplementedError(f"not implemented: 3dmood backbone {cfg.backbone!r} (only swin-b, the released "
                                  "checkpoint's layout, is built here)")
    swin = SwinTransformer(convert_weights=True, pretrain_img_size=384, embed_dims=128, depths=[2, 2, 18, 2],
                           num_heads=[4, 8, 16, 32], window_size=12, drop_path_rate=0.3, out_indices=(0, 1, 2, 3))
    ch = [256, 512, 1024]
    return GroundingDINO3D(
        basemodel=swin,
        neck=ChannelMapper(in_channels=ch, out_channels=256, num_outs=4, kernel_size=1, norm="GroupNorm",
                           num_groups=32, activation=None, bias=True),
        bbox3d_head=GroundingDINO3DHead(box_coder=GroundingDINO3DCoder()),
        roi2det3d=RoI2Det3D(nms=True, class_agnostic_nms=True, max_per_img=cfg.max_per_image,
                            score_threshold=cfg.score_threshold),
        fpn=FPN(in_channels_list=[128, *ch], out_channels=256, extra_blocks=None, start_index=0),
        depth_head=UniDepthHead(input_dims=[256, 256, 256, 256]),
    )


def _load_model(cfg: Mood3dConfig, root) -> _Mood3dRunner:
    path = cfg.checkpoint
    if root is not None and not path.startswith("/"):
        path = str(root / path)
    return _Mood3dRunner(cfg, path)
