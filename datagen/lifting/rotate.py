"""Rotation refinement of a lifted 3D box: gravity alignment, then a yaw search about gravity.

Frames and units (ARCHITECTURE.md): camera frame x right, y down, z forward, metres; boxes are
centre (3,) m, dims (W, H, L) m and R (3, 3) whose columns are the local axes (x spans L, y spans
H, z spans W); gravity is a unit down vector in the camera frame; an upright box has local y = g.

1. :func:`align_to_gravity`: the local axis most parallel to gravity becomes the H axis and is
   set exactly to g; the other two axes keep their extents and the heading that best preserves
   both of their horizontal directions; the result is canonical (W <= L, yaw in [0, pi)).
2. :func:`optimize_rotation`: yaw offsets about gravity through the box centre are scored with
   the translation loss (``box_fit_loss``: anchors inside, visible faces close to the cloud, 1 - GIoU
   of the projection), all offsets in one vectorised call: a coarse grid of +-yaw_range_deg in
   yaw_step_deg steps, then a finer grid of +-one coarse step around the best. The best offset
   is kept only when it lowers the loss by at least ``min_improvement`` at the *same* centre, so
   the change is the yaw's doing; the centre is then re-optimised by L-BFGS-B at the new yaw
   (kept if it lowers the loss further), since the centre was fitted for the old yaw, and the
   fine yaw grid is evaluated once more at that centre. Round objects (``shape="cylinder"``,
   ransac_pca's circle fits) are compared through their cylinder's outline and get no yaw
   search: turning a cylinder changes neither its silhouette nor its fit to the points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datagen.geometry.boxes import canonicalize, local_extents, rot_y
from datagen.geometry.gravity import gravity_aligned_frame, upright_rotation
from datagen.lifting.refine_config import RotateConfig, TranslateConfig
from datagen.lifting.translate import ImageSize, Shape, _loss_terms, _prepare, refine_center

__all__ = ["RotationResult", "align_to_gravity", "optimize_rotation"]


@dataclass
class RotationResult:
    """Outcome of :func:`optimize_rotation`.

    dimensions (3,) = (W, H, L) m, R (3, 3), center (3,) m: the refined, canonical box.
    yaw_delta_deg: the yaw change kept, degrees about gravity through the centre (positive
    increases ``yaw_about_gravity``; 0 when refused); canonicalisation may add a further exact
    180° turn of the same cuboid. improved: whether the yaw search changed the box.
    loss_before: loss of the gravity-aligned box at the input centre; loss_after: of the result.
    diagnostics: the best coarse and overall offsets (degrees) and their losses.
    """

    dimensions: np.ndarray
    R: np.ndarray
    center: np.ndarray
    yaw_delta_deg: float
    improved: bool
    loss_before: float
    loss_after: float
    diagnostics: dict[str, float] = field(default_factory=dict)


def align_to_gravity(dims: np.ndarray, R: np.ndarray, gravity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Make a box upright: its axis closest to gravity becomes H, exactly parallel to gravity.

    dims (3,) = (W, H, L) m, R (3, 3) columns = local axes, gravity (3,) down in the camera frame
    (any length). The extents travel with their axes (a box lying on its side gets H = the extent
    along gravity). The heading is the 2D Procrustes fit of the two remaining axes' horizontal
    directions, so a tilted box turns about the horizontal by the least amount. Returns the
    canonical (dims (3,), R (3, 3)) (W <= L, yaw in [0, pi) via ``canonicalize``); local y = g
    to rounding.
    """
    g = np.asarray(gravity, dtype=np.float64).reshape(3)
    g = g / np.linalg.norm(g)
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    ext = local_extents(np.asarray(dims, dtype=np.float64).reshape(3))  # along local x, y, z
    cos = R.T @ g
    k = int(np.argmax(np.abs(cos)))
    s = 1.0 if cos[k] >= 0 else -1.0
    # (a_{k+2}, a_k, a_{k+1}) is a cyclic, hence right-handed, order of the columns; flipping two
    # of them (when a_k points up) keeps it right-handed.
    i, j = (k + 2) % 3, (k + 1) % 3
    R_up = np.stack([s * R[:, i], s * R[:, k], R[:, j]], axis=1)
    new_dims = np.array([ext[j], ext[k], ext[i]])  # (W, H, L): z spans W, y H, x L
    M = gravity_aligned_frame(g) @ R_up  # ~ rot_y(yaw) in the gravity-aligned frame
    yaw = np.arctan2(M[0, 2] - M[2, 0], M[0, 0] + M[2, 2])
    return canonicalize(new_dims, upright_rotation(g, yaw))


def _yaw_offsets(range_deg: float, step_deg: float) -> np.ndarray:
    """Symmetric offsets (degrees) including 0: -m*step .. m*step, m = floor(range / step)."""
    m = int(np.floor(range_deg / step_deg + 1e-9))
    return step_deg * np.arange(-m, m + 1, dtype=np.float64)


def optimize_rotation(
    center: np.ndarray,
    dims: np.ndarray,
    R: np.ndarray,
    anchors: np.ndarray,
    points: np.ndarray,
    box2d_xyxy: np.ndarray,
    K: np.ndarray,
    gravity: np.ndarray,
    cfg: RotateConfig,
    translate_cfg: TranslateConfig,
    image_size: ImageSize = None,
    shape: Shape = "cuboid",
) -> RotationResult:
    """Gravity-align a box, then refine its yaw about gravity (module docstring).

    center (3,) m, dims (3,) = (W, H, L) m, R (3, 3): the box, camera frame (typically the output
    of the translation step); anchors (A, 3) m, points (P, 3) m: the object's points;
    box2d_xyxy (4,) px; K (3, 3); gravity (3,) down, camera frame; translate_cfg: the loss and
    the L-BFGS-B settings; image_size (w, h) px or None (then the projection is not clipped);
    shape: "cylinder" for round objects, whose 2D term uses the inscribed cylinder and whose yaw
    is not searched (it changes neither their silhouette nor their points' fit).
    """
    c = np.asarray(center, dtype=np.float64).reshape(3)
    args = _prepare(dims, R, anchors, points, box2d_xyxy, K, translate_cfg)
    tc = translate_cfg
    diag: dict[str, float] = {}

    def losses(Rs: np.ndarray, d: np.ndarray, at: np.ndarray = c) -> np.ndarray:
        """Losses of rotations Rs (3, 3) or (Y, 3, 3) with dims d at the centre ``at``: (1,) or (Y,)."""
        G = Rs.shape[0] if Rs.ndim == 3 else 1
        c_g = np.broadcast_to(at, (G, 3))
        return _loss_terms(c_g, d, Rs, *args[2:], tc, image_size, with_iou=False, shape=shape)["loss"]

    if cfg.gravity_align:
        d_a, R_a = align_to_gravity(args[0], args[1], gravity)
    else:
        d_a, R_a = canonicalize(args[0], args[1])
    # R_a @ rot_y(delta) turns the box about its own y axis, which is gravity after alignment.
    # The coarse offsets include 0, so the aligned box's own loss comes with them.
    coarse = _yaw_offsets(cfg.yaw_range_deg if cfg.yaw_refine and shape == "cuboid" else 0.0, cfg.yaw_step_deg)
    l_coarse = losses(R_a @ rot_y(np.deg2rad(coarse)), d_a)
    loss0 = float(l_coarse[coarse.size // 2])

    def unchanged() -> RotationResult:
        return RotationResult(d_a, R_a, c.copy(), 0.0, False, loss0, loss0, diag)

    if coarse.size == 1:
        return unchanged()

    offsets, vals = coarse, l_coarse
    b = int(np.argmin(l_coarse))
    diag.update(coarse_best_deg=float(coarse[b]), coarse_best_loss=float(l_coarse[b]))
    if cfg.yaw_fine_steps > 0:
        fine = coarse[b] + np.linspace(-cfg.yaw_step_deg, cfg.yaw_step_deg, cfg.yaw_fine_steps + 2)[1:-1]
        l_fine = losses(R_a @ rot_y(np.deg2rad(fine)), d_a)
        offsets, vals = np.concatenate([coarse, fine]), np.concatenate([l_coarse, l_fine])
    b = int(np.argmin(vals))
    delta, loss_yaw = float(offsets[b]), float(vals[b])
    diag.update(best_deg=delta, best_loss=loss_yaw)
    if delta == 0.0 or not loss_yaw < loss0 - cfg.min_improvement:
        return unchanged()

    R_new = R_a @ rot_y(np.deg2rad(delta))
    c_new, loss_new = c.copy(), loss_yaw
    if cfg.retranslate == "lbfgs" and cfg.retranslate_max_iter > 0:
        c_new, loss_new = refine_center(
            c, d_a, R_new, *args[2:], image_size, tc, max_iter=cfg.retranslate_max_iter, loss_at_start=loss_yaw,
            shape=shape,
        )
        if cfg.yaw_fine_steps > 0:
            # The yaw was chosen at the old centre; the fine grid again, at the new one.
            fine = delta + np.linspace(-cfg.yaw_step_deg, cfg.yaw_step_deg, cfg.yaw_fine_steps + 2)[1:-1]
            l_fine = losses(R_a @ rot_y(np.deg2rad(fine)), d_a, c_new)
            b = int(np.argmin(l_fine))
            if l_fine[b] < loss_new:
                delta, loss_new = float(fine[b]), float(l_fine[b])
                R_new = R_a @ rot_y(np.deg2rad(delta))
    d_out, R_out = canonicalize(d_a, R_new)
    return RotationResult(d_out, R_out, c_new, delta, True, loss0, float(loss_new), diag)
