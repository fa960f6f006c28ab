"""Generator ``sam3d``: SAM 3D Objects' mesh of each masked object, aligned to the depth, boxed.

The paper (WildDet3D-Data, multi-model candidate generation): "SAM-3D: Reconstructs a 3D mesh from
the object mask and depth-derived point map, then extracts an oriented bounding box from the mesh
vertices." It gives the largest share of accepted boxes (40.4%, human rejection 17.3%).

The model code is the ``sam3d`` package on the index (it vendors facebookresearch/sam-3d-objects'
inference pipeline; running it also needs torch, hydra, omegaconf and pytorch3d). Its checkpoint is
the SAM 3D Objects release folder; ``[candidates.sam3d] pipeline_config`` names its
``checkpoints/hf/pipeline.yaml`` (never downloaded). ``datagen backends list`` says
``missing_dependency`` or ``needs_checkpoint`` until both are there.

Per object with a mask (SAM-3D is mask-prompted; box-only objects get no candidate):

1. Inputs: the original image (H, W, 3) uint8, the object's mask at that size, and the point map
   of our depth (working resolution, back-projected with our K) in SAM 3D's camera convention
   (PyTorch3D: x left, y up, z forward, i.e. ours with x and y negated), invalid pixels NaN; the
   pipeline resizes it to the image.
2. Output: the decoded mesh (``glb``, a trimesh in the y-up object frame) and its layout
   (``rotation`` quaternion w, x, y, z; ``translation`` (3,); ``scale`` (3,)). As SAM 3D's own
   layout code does, vertices go back to z-up (v @ M.T, M = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]) and
   through scale, then rotation (row vectors: v @ R), then translation, which lands them in the
   PyTorch3D camera frame; negating x and y gives ours (:func:`sam3d_mesh_to_camera`).
3. Ours, on the CPU: the mesh is aligned to the object's scene points (scale and translation, the
   depth fixes them) and boxed by the gravity-aligned least-area box of its hull
   (:func:`datagen.lifting.mesh_box.box_from_model_mesh`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.geometry.boxes import quat_to_matrix
from datagen.geometry.camera import backproject_depth
from datagen.lifting.context import ImageContext, ObjectTarget
from datagen.lifting.mesh_box import box_from_model_mesh
from datagen.lifting.ransac_pca import FitResult
from datagen.models.base import CandidateGenerator
from datagen.models.model_inputs import load_rgb, original_mask, to_numpy

__all__ = ["Sam3dConfig", "Sam3dGenerator", "sam3d_mesh_to_camera", "sam3d_pointmap"]

# OpenCV camera (x right, y down, z forward) <-> PyTorch3D camera (x left, y up, z forward).
CV_TO_P3D = np.array([-1.0, -1.0, 1.0])
# SAM 3D's mesh export turned z-up vertices to y-up by v @ Y_UP; its layout code turns them back by v @ Y_UP.T.
Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class Sam3dConfig(Section):
    """SAM 3D Objects (through the ``sam3d`` package): where the release is, how it runs."""

    pipeline_config: str = Field("", description="the SAM 3D Objects release's checkpoints/hf/pipeline.yaml "
                                 "(absolute, or relative to the workspace); never downloaded")
    device: str = Field("cuda", description="torch device the pipeline runs on")
    compile: bool = Field(False, description="torch.compile the pipeline (slow start, faster batches)")
    align_to_depth: bool = Field(True, description="(ours) align each mesh to the object's depth points "
                                 "(scale and translation) before boxing it")
    align_iterations: int = Field(30, ge=1, description="(ours) alignment iterations (ICP without rotation)")


def sam3d_pointmap(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The point map SAM 3D takes: depth (h, w) m with K (3, 3) at that resolution -> (h, w, 3)
    float32 in the PyTorch3D camera frame (ours with x and y negated), NaN where there is no depth."""
    D = np.asarray(depth_m, dtype=np.float64)
    h, w = D.shape
    pts, pix = backproject_depth(D, K)
    out = np.full((h, w, 3), np.nan, dtype=np.float32)
    out[pix[:, 1], pix[:, 0]] = (pts * CV_TO_P3D).astype(np.float32)
    return out


def sam3d_mesh_to_camera(vertices: np.ndarray, rotation_wxyz: Any, translation: Any, scale: Any) -> np.ndarray:
    """SAM 3D mesh vertices (N, 3) (y-up object frame) placed by its layout -> (N, 3) m in our camera
    frame. rotation (4,) w, x, y, z; translation (3,); scale (3,) or scalar (any leading 1-dims)."""
    q = to_numpy(rotation_wxyz).reshape(-1)[-4:]
    t = to_numpy(translation).reshape(-1)[-3:]
    s = to_numpy(scale).reshape(-1)
    s = np.full(3, s[0]) if s.size == 1 else s[-3:]
    v = np.asarray(vertices, dtype=np.float64) @ Y_UP.T
    p3d = (v * s) @ quat_to_matrix(q) + t  # Transform3d().scale(s).rotate(R).translate(t), row vectors
    return p3d * CV_TO_P3D


class Sam3dGenerator(CandidateGenerator):
    name = "sam3d"
    description = "SAM 3D Objects mesh from mask + point map, aligned to the depth, gravity-aligned box (paper)"
    config_model = Sam3dConfig
    resources = Resources(cpus=4.0, gpus=1.0, memory_gb=32.0)
    requires = ("sam3d", "torch", "hydra", "omegaconf", "pytorch3d")
    checkpoint_keys = ("pipeline_config",)

    model: Any = None

    def setup(self, config: Config) -> None:
        super().setup(config)
        from sam3d.loaders import ObjectsInference  # the vendored SAM 3D Objects pipeline

        self.model = ObjectsInference(str(self.local_path("pipeline_config")), compile=self.settings.compile)

    def fit_image(self, image: ImageContext, objects: list[ObjectTarget]) -> list[FitResult | None]:
        if self.model is None:
            raise RuntimeError("sam3d: setup() has not loaded the pipeline")
        rgb = load_rgb(image)
        pointmap = sam3d_pointmap(image.depth_m, image.K)
        h, w = image.depth_m.shape
        out: list[FitResult | None] = []
        for t in objects:
            mask = original_mask(image, t.obj)
            if mask is None:
                out.append(None)  # mask-prompted model: nothing for a box-only object
                continue
            seed = int(t.rng.integers(0, 2**31 - 1))
            res = self.model(rgb, mask, seed=seed, pointmap=_as_tensor(pointmap))
            out.append(self.box_of_output(res, t, image, (w, h)))
        return out

    def box_of_output(self, res: dict[str, Any], target: ObjectTarget, image: ImageContext,
                      size: tuple[int, int]) -> FitResult | None:
        """One pipeline output -> the object's box (None when the pipeline decoded no mesh)."""
        mesh = res.get("glb")
        if mesh is None:
            return None
        V = sam3d_mesh_to_camera(np.asarray(mesh.vertices), res["rotation"], res["translation"], res["scale"])
        fit = box_from_model_mesh(V, np.asarray(mesh.faces), target.points.points, image.K, size, image.gravity,
                                  align=self.settings.align_to_depth, iterations=self.settings.align_iterations,
                                  rng=target.rng)
        fit.diagnostics["mesh_vertices"] = float(len(V))
        return fit


def _as_tensor(pointmap: np.ndarray):
    """The point map as the pipeline wants it: a torch tensor (h, w, 3) float32."""
    import torch

    return torch.from_numpy(pointmap)
