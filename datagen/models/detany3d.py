"""Generator ``detany3d``: DetAny3D's 3D box for each 2D box prompt.

The paper (WildDet3D-Data, multi-model candidate generation): "DetAny3D: Directly regresses a 3D
box from each 2D box using dense feature extraction." (human rejection 42.9%, selection share 14.5%).

The model code is the DetAny3D repository (OpenDriveLab; ``wrap_model.py``, ``train_utils.py``,
``detect_anything/``), which is not a package on the index: ``[candidates.detany3d] repo_dir`` names a
checkout, ``checkpoint`` its weights and ``config`` its inference YAML; ``datagen backends list``
says ``missing_dependency`` without torch and ``needs_checkpoint`` until the three exist. Nothing is
downloaded.

Per image (every annotation's box is a prompt):

1. Inputs (:func:`detany3d_inputs`, as the repository's deploy script prepares them): the original
   image resized so its long side is ``input_size`` (SAM's ResizeLongestSide), centre-cropped to
   multiples of 14 (the ViT patch), normalised with SAM's pixel mean and std and padded to a square;
   the 2D boxes scaled and shifted by the same resize and crop (the deploy script forgets the crop's
   shift; we apply it).
2. Outputs per prompt: the decoded box (x, y, z, w, h, l, yaw) and the rotation matrix of its 6-D
   pose, in the camera of the predicted K (3, 3) at the model's input pixels. DetAny3D's box has
   local x spanning w, y spanning h, z spanning l (columns of R); ours has local x spanning L and z
   spanning W, so R_ours = [R_z, R_y, -R_x] and (W, H, L) = (w, h, l) (:func:`detany3d_boxes`).
3. The predicted K is taken back to the original image's pixels (undo crop and resize), and each box
   is moved from that camera to ours so that it looks the same in the image
   (:func:`datagen.geometry.camera.rebase_boxes_intrinsics`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np
from pydantic import BaseModel, Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.geometry.camera import rebase_boxes_intrinsics, scale_intrinsics
from datagen.lifting.context import ImageContext, ObjectTarget
from datagen.lifting.ransac_pca import FitResult
from datagen.models.base import BackendState, BackendStatus, CandidateGenerator
from datagen.models.model_inputs import load_rgb, original_box, original_K, to_numpy

__all__ = ["DetAny3dConfig", "DetAny3dGenerator", "DetAny3dInputs", "detany3d_boxes", "detany3d_inputs"]

SAM_MEAN = np.array([123.675, 116.28, 103.53])
SAM_STD = np.array([58.395, 57.12, 57.375])
PATCH = 14


class DetAny3dConfig(Section):
    """DetAny3D (a checkout of its repository): where the code, config and weights are."""

    repo_dir: str = Field("", description="a DetAny3D checkout (holds wrap_model.py and train_utils.py)")
    config: str = Field("", description="its inference YAML (e.g. detect_anything/configs/inference.yaml)")
    checkpoint: str = Field("", description="its checkpoint .pth; never downloaded")
    device: str = Field("cuda", description="torch device")
    input_size: int = Field(896, gt=0, description="long side of the model input (its cfg.model.pad)")


@dataclass
class DetAny3dInputs:
    """One image prepared for DetAny3D: ``image`` (3, S, S) float32 normalised and padded, ``boxes``
    (N, 4) XYXY at the model input's pixels, ``scale`` (resize factor), ``offset`` (dx, dy) of the
    crop, ``size`` (w, h) before padding."""

    image: np.ndarray
    boxes: np.ndarray
    scale: float
    offset: tuple[int, int]
    size: tuple[int, int]

    def K_to_original(self, K_model: np.ndarray) -> np.ndarray:
        """A K (3, 3) at the model input's pixels -> the same camera in the original image's pixels."""
        K = np.array(K_model, dtype=np.float64, copy=True)
        K[0, 2] += self.offset[0]
        K[1, 2] += self.offset[1]
        return scale_intrinsics(K, 1.0 / self.scale, 1.0 / self.scale)


def detany3d_inputs(rgb: np.ndarray, boxes_xyxy: np.ndarray, input_size: int) -> DetAny3dInputs:
    """rgb (H, W, 3) uint8 and boxes (N, 4) XYXY px of it -> the model's inputs (see the module)."""
    H, W = rgb.shape[:2]
    s = input_size / max(H, W)
    h, w = int(H * s + 0.5), int(W * s + 0.5)
    img = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    ch, cw = (h // PATCH) * PATCH, (w // PATCH) * PATCH
    dy, dx = h // 2 - ch // 2, w // 2 - cw // 2
    img = (img[dy:dy + ch, dx:dx + cw] - SAM_MEAN) / SAM_STD
    padded = np.zeros((input_size, input_size, 3))
    padded[:ch, :cw] = img
    # The resize's pixel mapping (pixel-centre convention, as scale_intrinsics), then the crop's shift.
    b = (np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4) + 0.5) * (w / W) - 0.5
    b = b - np.array([dx, dy, dx, dy], dtype=np.float64)
    return DetAny3dInputs(padded.transpose(2, 0, 1).astype(np.float32), b, w / W, (dx, dy), (cw, ch))


def detany3d_boxes(decoded: Any, rot_mats: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DetAny3D boxes (N, 7) = (x, y, z, w, h, l, yaw) with rotations (N, 3, 3) (columns: its local x
    spanning w, y spanning h, z spanning l) -> centre (N, 3) m, dimensions (N, 3) = (W, H, L), R (N, 3, 3)
    in our convention (local x spans L, y spans H, z spans W), the same camera frame."""
    b = to_numpy(decoded).reshape(-1, 7)
    Rd = to_numpy(rot_mats).reshape(-1, 3, 3)
    R = np.stack([Rd[:, :, 2], Rd[:, :, 1], -Rd[:, :, 0]], -1)
    return b[:, :3], b[:, 3:6].copy(), R


class DetAny3dGenerator(CandidateGenerator):
    name = "detany3d"
    description = "DetAny3D: a 3D box regressed from each 2D box prompt (paper)"
    config_model = DetAny3dConfig
    resources = Resources(cpus=2.0, gpus=1.0, memory_gb=16.0)
    requires = ("torch",)
    checkpoint_keys = ("repo_dir", "config", "checkpoint")
    REPO_FILES: ClassVar[tuple[str, ...]] = ("wrap_model.py", "train_utils.py")

    model: Any = None

    @classmethod
    def status(cls, settings: BaseModel | None = None, root: Path | None = None) -> BackendStatus:
        st = super().status(settings, root)
        if st.state is not BackendState.ready:
            return st
        settings = settings if settings is not None else cls.config_model()
        repo = _resolve(settings.repo_dir, root)  # type: ignore[attr-defined]
        for f in cls.REPO_FILES:
            if not (repo / f).exists():
                return BackendStatus(BackendState.missing_dependency, f"{repo / f} (the DetAny3D checkout's code)")
        return st

    def setup(self, config: Config) -> None:
        super().setup(config)
        root = self.ws.root if self.ws is not None else None
        self.model = _Runner(self.settings, root)

    def fit_image(self, image: ImageContext, objects: list[ObjectTarget]) -> list[FitResult | None]:
        if self.model is None:
            raise RuntimeError("detany3d: setup() has not loaded the model")
        boxes = np.array([original_box(t.obj) for t in objects]).reshape(-1, 4)
        inputs = detany3d_inputs(load_rgb(image), boxes, self.settings.input_size)
        out = self.model.predict(inputs)
        return self.fits_of_output(out, inputs, original_K(image))

    def fits_of_output(self, out: dict[str, Any], inputs: DetAny3dInputs, K_orig: np.ndarray) -> list[FitResult | None]:
        """Model output (``boxes3d`` (N, 7), ``rot_mats`` (N, 3, 3), ``K`` (3, 3) at the input's pixels,
        optional ``box_iou`` (N,)) -> one box per prompt, in our camera (K_orig: ours, original pixels)."""
        c, d, R = detany3d_boxes(out["boxes3d"], out["rot_mats"])
        K_src = inputs.K_to_original(to_numpy(out["K"]).reshape(3, 3))
        c, d, R = rebase_boxes_intrinsics(c, d, R, K_src, K_orig)
        ious = to_numpy(out["box_iou"]).reshape(-1) if out.get("box_iou") is not None else None
        fits: list[FitResult | None] = []
        for i in range(c.shape[0]):
            ok = np.all(np.isfinite(c[i])) and np.all(d[i] > 0) and c[i, 2] > 0
            diag = {"pred_fx_px": float(K_src[0, 0])}
            if ious is not None:
                diag["pred_box_iou"] = float(ious[i])
            fits.append(FitResult(center=c[i], dimensions=d[i], R=R[i], diagnostics=diag) if ok else None)
        return fits


def _resolve(path: str, root: Path | None) -> Path:
    p = Path(path)
    return p if p.is_absolute() or root is None else Path(root) / p


class _Runner:
    """DetAny3D's WrapModel with its checkpoint, run as the repository's deploy script runs it."""

    def __init__(self, cfg: DetAny3dConfig, root: Path | None):
        import torch
        import yaml

        repo = _resolve(cfg.repo_dir, root)
        if str(repo) not in sys.path:
            sys.path.insert(0, str(repo))
        from box import Box
        from train_utils import decode_bboxes, rotation_6d_to_matrix
        from wrap_model import WrapModel

        self.torch, self.decode, self.rot6d = torch, decode_bboxes, rotation_6d_to_matrix
        with open(_resolve(cfg.config, root)) as f:
            self.cfg = Box(yaml.safe_load(f))
        self.device = cfg.device if torch.cuda.is_available() or not cfg.device.startswith("cuda") else "cpu"
        model = WrapModel(self.cfg)
        state = torch.load(_resolve(cfg.checkpoint, root), map_location=self.device)["state_dict"]
        own = model.state_dict()
        # As its deploy script: weights whose name and shape match are loaded, the others keep their init.
        model.load_state_dict({k: (state[k] if k in state and state[k].shape == v.shape else v)
                               for k, v in own.items()})
        model.to(self.device)
        model.setup()
        self.model = model.eval()

    def predict(self, inputs: DetAny3dInputs) -> dict[str, Any]:
        t = self.torch
        img = t.from_numpy(inputs.image)[None].to(self.device)
        # Its DINO branch takes the same crop normalised with ImageNet's statistics instead of SAM's.
        raw = img * t.tensor(SAM_STD, dtype=t.float32, device=self.device).view(1, 3, 1, 1) + t.tensor(
            SAM_MEAN, dtype=t.float32, device=self.device).view(1, 3, 1, 1)
        dino = (raw / 255.0 - t.tensor([0.485, 0.456, 0.406], device=self.device).view(1, 3, 1, 1)) / t.tensor(
            [0.229, 0.224, 0.225], device=self.device).view(1, 3, 1, 1)
        w, h = inputs.size
        ps = self.cfg.model.image_encoder.patch_size
        pad = (h // ps, w // ps) if self.cfg.model.vit_pad_mask else (inputs.image.shape[1] // ps,) * 2
        batch = {"images": img, "vit_pad_size": t.tensor(pad, device=self.device)[None],
                 "images_shape": t.tensor([h, w], dtype=t.float32, device=self.device)[None],
                 "image_for_dino": dino[:, :, :h, :w], "boxes_coords": t.from_numpy(inputs.boxes).int().to(self.device)}
        with t.no_grad():
            ret = self.model(batch)
            K = ret["pred_K"]
            _, boxes3d = self.decode(ret, self.cfg, K)
            rot = self.rot6d(ret["pred_pose_6d"])
        ious = ret.get("pred_box_ious")
        return {"boxes3d": boxes3d, "rot_mats": rot, "K": K.reshape(-1, 3, 3)[0],
                "box_iou": ious.max(dim=-1).values if ious is not None else None}
