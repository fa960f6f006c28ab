"""Ground truth of the objects of one rendered scene, in the camera frame (ARCHITECTURE.md).

Boxes: ``dimensions`` (W, H, L) m, ``R_cam`` columns = box local axes in the camera frame, local
y = gravity (the objects stand upright), stored canonicalised (W <= L, yaw in [0, pi)); corners in
the Omni3D order from :func:`datagen.geometry.boxes.box_corners`.
2D boxes are XYXY in pixels with pixel (col i, row j) centred at (i, j): a mask covering columns
i0..i1 spans [i0 - 0.5, i1 + 0.5], which is also the pixel area a COCO box [x, y, w, h] describes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.geometry.boxes import box_corners, canonicalize
from datagen.synth.render import RenderOutput
from datagen.synth.scene import Scene, clip_box, truncation_of


@dataclass
class ObjectTruth:
    """One annotated object. Boxes XYXY px; center_cam (3,) m; dimensions (W, H, L) m; R_cam (3, 3);
    corners_cam (8, 3) m; mask (H, W) bool of visible pixels; visibility = visible / unoccluded
    in-image pixels; truncation = share of the projected box's area outside the image."""

    object_index: int
    category: str
    mask: np.ndarray
    bbox2D_tight: list[float]
    bbox2D_proj: list[float]
    bbox2D_trunc: list[float]
    center_cam: np.ndarray
    dimensions: np.ndarray
    R_cam: np.ndarray
    corners_cam: np.ndarray
    visibility: float
    truncation: float
    segmentation_pts: int
    lidar_pts: int
    mode: str


def mask_xyxy(mask: np.ndarray) -> list[float]:
    """Tight box (XYXY px, pixel-centre convention) of the pixel area of a non-empty mask (H, W)."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return [cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5]


def annotate(
    scene: Scene, rendered: RenderOutput, depth_measured_m: np.ndarray, min_visible_px: int
) -> tuple[list[ObjectTruth], int]:
    """Ground truth of every object with at least ``min_visible_px`` visible pixels.

    depth_measured_m (H, W) m is the map that gets written (0 = no measurement); ``lidar_pts``
    counts its valid pixels inside each mask. Returns (annotations, number of objects dropped).
    """
    cam = scene.camera
    W, H = cam.width, cam.height
    R_cw = cam.R_wc.T
    out: list[ObjectTruth] = []
    dropped = 0
    # One pass over the id map instead of one full-image comparison per object.
    flat = rendered.obj_index.ravel()
    order = np.argsort(flat, kind="stable")
    per_id = np.bincount(flat + 1, minlength=len(scene.objects) + 1)  # entry 0: room / nothing
    counts = per_id[1:]
    starts = np.concatenate([[0], np.cumsum(per_id)])
    for i, obj in enumerate(scene.objects):
        if not obj.annotated:
            continue
        n_vis = int(counts[i])
        if n_vis < min_visible_px:
            dropped += 1
            continue
        pix = order[starts[i + 1]: starts[i + 2]]
        mask = np.zeros(H * W, dtype=bool)
        mask[pix] = True
        mask = mask.reshape(H, W)
        c_w, dims, R_w = obj.box_world()
        center = R_cw @ (c_w - cam.C_w)
        dims_c, R_c = canonicalize(dims, R_cw @ R_w)
        corners = box_corners(center, dims_c, R_c)
        uv = cam.project(corners)
        proj = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        visibility = n_vis / max(int(rendered.unoccluded_px[i]), n_vis)
        out.append(
            ObjectTruth(
                object_index=i,
                category=obj.spec.category,
                mask=mask,
                bbox2D_tight=[float(x) for x in mask_xyxy(mask)],
                bbox2D_proj=[float(x) for x in proj],
                bbox2D_trunc=[float(x) for x in clip_box(proj, W, H)],
                center_cam=center,
                dimensions=dims_c,
                R_cam=R_c,
                corners_cam=corners,
                visibility=float(visibility),
                truncation=truncation_of(proj, W, H),
                segmentation_pts=n_vis,
                lidar_pts=int(np.count_nonzero(depth_measured_m.ravel()[pix] > 0)),
                mode=obj.mode,
            )
        )
    return out, dropped
