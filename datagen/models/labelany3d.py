"""Generator ``labelany3d``: LabelAny3D's object-crop -> mesh reconstruction, aligned to the depth, boxed.

The paper (WildDet3D-Data, multi-model candidate generation): "LabelAny3D: Single-image 3D
reconstruction that lifts 2D crops to 3D meshes and aligns them to the scene depth." (human
rejection 21.3%, selection share 13.0%).

LabelAny3D (UVA-Computer-Vision-Lab) is a batch pipeline of scripts, not a package: its
reconstruction step runs TRELLIS (microsoft/TRELLIS, ``trellis`` from its repository; not on the
package index) on each object's crop. This adapter runs that step itself: ``[candidates.labelany3d]
trellis_model`` names a local TRELLIS image-to-3D model folder (never downloaded); ``datagen backends
list`` says ``missing_dependency`` without ``trellis``/torch and ``needs_checkpoint`` without the
folder. A LabelAny3D run's own output (``COCO3D_*.json``, Omni3D format) can be brought in with
``datagen candidates import`` instead.

Per object with a mask:

1. Input (:func:`object_crop`, as LabelAny3D's ``get_crops`` prepares them): the object's pixels
   cut out by its mask on a transparent background, the square around its 2D box grown by
   ``crop_padding`` on each side, resized to ``crop_size``: an RGBA image.
2. Output: TRELLIS's mesh in its normalised object frame (z up, within the unit cube).
3. Alignment (ours; LabelAny3D aligns by depth too): the mesh stands upright (its z along -gravity)
   and is turned about gravity by each of ``yaw_steps`` yaws, then finer around the best; at each,
   its scale and translation are fitted to the object's scene points
   (:func:`datagen.lifting.mesh_box.align_mesh_to_points`); the yaw with the smallest residual wins,
   and the placed mesh is boxed by the gravity-aligned least-area box of its hull (the step SAM-3D's
   meshes go through).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import Resources
from datagen.geometry.gravity import upright_rotation
from datagen.lifting.context import ImageContext, ObjectTarget
from datagen.lifting.mesh_box import align_mesh_to_points, gravity_aligned_box
from datagen.lifting.ransac_pca import FitResult
from datagen.models.base import CandidateGenerator
from datagen.models.model_inputs import load_rgb, original_box, original_mask, to_numpy

if TYPE_CHECKING:
    import trimesh

__all__ = ["LabelAny3dConfig", "LabelAny3dGenerator", "object_crop", "place_canonical_mesh"]

# TRELLIS's object frame (z up) -> a box's local frame in ours (y down along gravity): x -> x,
# y -> z, z -> -y.
Z_UP_TO_LOCAL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class LabelAny3dConfig(Section):
    """LabelAny3D's reconstruction step (TRELLIS image-to-3D on each object crop) and our alignment."""

    trellis_model: str = Field("", description="local TRELLIS image-to-3D model folder (e.g. a copy of "
                               "TRELLIS-image-large); never downloaded")
    device: str = Field("cuda", description="torch device")
    crop_padding: float = Field(0.1, ge=0.0, description="the crop square grows by this share of its side, per side")
    crop_size: int = Field(518, gt=0, description="crop side in px given to TRELLIS")
    yaw_steps: int = Field(12, ge=1, description="(ours) yaws about gravity tried when placing the mesh (then 5 finer)")
    align_iterations: int = Field(20, ge=1, description="(ours) alignment iterations per yaw")


def object_crop(rgb: np.ndarray, mask: np.ndarray, box_xyxy: np.ndarray, padding: float, size: int
                ) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The object cut out for image-to-3D: rgb (H, W, 3) uint8, mask (H, W) bool, its 2D box XYXY px ->
    (RGBA crop (size, size, 4) uint8, alpha = mask; (x0, y0, side) of the square in the image's pixels).
    The square is centred on the box, its side the box's longer side times (1 + 2 padding); pixels
    outside the image are transparent."""
    H, W = mask.shape
    x0, y0, x1, y1 = np.asarray(box_xyxy, dtype=np.float64)
    side = max(x1 - x0, y1 - y0) * (1.0 + 2.0 * padding)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    sx, sy = cx - side / 2.0, cy - side / 2.0
    rgba = np.zeros((H, W, 4), dtype=np.uint8)
    rgba[..., :3] = rgb
    rgba[..., 3] = np.where(mask, 255, 0)
    # One affine warp: crop pixel (i, j) centre -> image point (sx + (i + 0.5) side / size - 0.5, ...).
    k = side / size
    M = np.array([[k, 0.0, sx + 0.5 * k - 0.5], [0.0, k, sy + 0.5 * k - 0.5]])
    crop = cv2.warpAffine(rgba, M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    crop[..., :3] = np.where(crop[..., 3:] > 0, crop[..., :3], 0)
    return crop, (float(sx), float(sy), float(side))


def place_canonical_mesh(mesh: trimesh.Trimesh, points: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                         gravity: np.ndarray, yaw_steps: int, iterations: int,
                         rng: np.random.Generator | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """A mesh in a z-up object frame placed on an object's scene points: upright, turned about gravity,
    scaled and moved. ``yaw_steps`` yaws are tried with a short alignment each (scale and translation,
    a quarter of ``iterations``), then five yaws within half a step of the best with the full one; the
    smallest median residual wins. Returns the placed vertices (N, 3) m camera frame and diagnostics
    (yaw, scale, residual)."""
    P = np.asarray(points, dtype=np.float64)
    V0 = np.asarray(mesh.vertices, dtype=np.float64) @ Z_UP_TO_LOCAL.T
    V0 = V0 - 0.5 * (V0.min(0) + V0.max(0))
    # Start at the points' size: the model's frame is normalised, the depth is metric.
    s0 = float(np.linalg.norm(P.max(0) - P.min(0))) / max(float(np.linalg.norm(V0.max(0) - V0.min(0))), 1e-9)

    import trimesh  # here, not at import: the registry imports every backend's module

    def placed(yaw: float, its: int, samples: int) -> tuple[float, np.ndarray, float]:
        V = (s0 * V0) @ upright_rotation(gravity, yaw).T + np.median(P, axis=0)
        al = align_mesh_to_points(trimesh.Trimesh(vertices=V, faces=mesh.faces, process=False), P, K, image_size,
                                  iterations=its, n_samples=samples, rng=rng)
        return al.residual_m, al.apply(V), s0 * al.scale

    step = 2.0 * np.pi / yaw_steps
    coarse = [(placed(y, max(iterations // 4, 1), 3000), y) for y in np.arange(yaw_steps) * step]
    y0 = min(coarse, key=lambda r: r[0][0])[1]
    fine = [(placed(y, iterations, 8000), y) for y in y0 + np.linspace(-0.5, 0.5, 5) * step]
    (res, V, scale), yaw = min(fine, key=lambda r: r[0][0])
    return V, {"mesh_yaw_deg": float(np.degrees(yaw) % 360.0), "mesh_scale": scale, "mesh_residual_m": res}


class LabelAny3dGenerator(CandidateGenerator):
    name = "labelany3d"
    description = "LabelAny3D: object crop -> TRELLIS mesh, aligned to the depth, gravity-aligned box (paper)"
    config_model = LabelAny3dConfig
    resources = Resources(cpus=4.0, gpus=1.0, memory_gb=24.0)
    requires = ("trellis", "torch")
    checkpoint_keys = ("trellis_model",)

    model: Any = None

    def setup(self, config: Config) -> None:
        super().setup(config)
        from trellis.pipelines import TrellisImageTo3DPipeline

        pipe = TrellisImageTo3DPipeline.from_pretrained(str(self.local_path("trellis_model")))
        if self.settings.device.startswith("cuda"):
            pipe.cuda()
        self.model = pipe

    def fit_image(self, image: ImageContext, objects: list[ObjectTarget]) -> list[FitResult | None]:
        if self.model is None:
            raise RuntimeError("labelany3d: setup() has not loaded TRELLIS")
        from PIL import Image

        rgb = load_rgb(image)
        out: list[FitResult | None] = []
        for t in objects:
            mask = original_mask(image, t.obj)
            if mask is None:
                out.append(None)  # a crop needs the object's outline
                continue
            crop, _ = object_crop(rgb, mask, original_box(t.obj), self.settings.crop_padding, self.settings.crop_size)
            res = self.model.run(Image.fromarray(crop, "RGBA"), seed=int(t.rng.integers(0, 2**31 - 1)),
                                 formats=["mesh"])
            m = res["mesh"][0]
            import trimesh

            mesh = trimesh.Trimesh(vertices=to_numpy(m.vertices), faces=to_numpy(m.faces).astype(np.int64),
                                   process=False)
            out.append(self.box_of_mesh(mesh, t, image))
        return out

    def box_of_mesh(self, mesh: trimesh.Trimesh, target: ObjectTarget, image: ImageContext) -> FitResult:
        """A TRELLIS mesh (z-up object frame) -> the object's box in the camera frame."""
        h, w = image.depth_m.shape
        V, diag = place_canonical_mesh(mesh, target.points.points, image.K, (w, h), image.gravity,
                                       self.settings.yaw_steps, self.settings.align_iterations, target.rng)
        fit = gravity_aligned_box(V, image.gravity)
        fit.diagnostics.update(diag)
        return fit
