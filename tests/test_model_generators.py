"""The model generators' own pre- and post-processing, on fabricated model outputs (no model code, no
weights here): inputs in the models' conventions, outputs -> our boxes, matching, backends' states."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from datagen.geometry.boxes import box_corners, matrix_to_quat
from datagen.geometry.camera import project_boxes, rebase_boxes_intrinsics
from datagen.geometry.gravity import gravity_from_roll_pitch, upright_rotation
from datagen.geometry.iou import iou_3d
from datagen.lifting.context import ImageContext, ObjectTarget
from datagen.lifting.mesh_box import visible_surface
from datagen.lifting.object_points import ObjectPoints
from datagen.models.base import BackendState
from datagen.models.detany3d import DetAny3dConfig, DetAny3dGenerator, detany3d_inputs
from datagen.models.labelany3d import LabelAny3dGenerator, object_crop, place_canonical_mesh
from datagen.models.mood3d import Mood3dConfig, Mood3dGenerator, text_prompts
from datagen.models.registry import list_backends
from datagen.models.sam3d import CV_TO_P3D, Y_UP, Sam3dGenerator, sam3d_mesh_to_camera, sam3d_pointmap
from datagen.synth.shapes import CATEGORIES, build_object

W, H = 640, 480
K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
G = gravity_from_roll_pitch(0.0, 0.2)


def chair(center=(0.2, 0.5, 3.0), yaw=0.6):
    """A synth chair mesh in the camera frame and its GT box (c, (W, H, L), R); also its z-up object frame."""
    spec = next(c for c in CATEGORIES if c.name == "chair")
    om = build_object(spec, np.array([0.5, 0.55, 0.9]), np.random.default_rng(3))
    V = om.vertices
    local = np.stack([V[:, 0], -(V[:, 2] - om.size_uvz[2] / 2.0), V[:, 1]], 1)
    R = upright_rotation(G, yaw)
    c = np.asarray(center)
    mesh = trimesh.Trimesh(local @ R.T + c, om.triangles, process=False)
    zup = trimesh.Trimesh(np.stack([V[:, 0], V[:, 1], V[:, 2] - om.size_uvz[2] / 2.0], 1), om.triangles, process=False)
    return mesh, (c, np.array([om.size_uvz[1], om.size_uvz[2], om.size_uvz[0]]), R), zup


def iou(fit, gt) -> float:
    return float(iou_3d(fit.center, fit.dimensions, fit.R, *gt))


def target(points: np.ndarray, obj: dict) -> ObjectTarget:
    pts = ObjectPoints(points=points, anchors=points[:256], n_points=len(points), occlusion_ratio=0.0, source="mask")
    return ObjectTarget(obj, pts, np.random.default_rng(0))


def test_model_backends_say_what_is_missing():
    states = {r["name"]: r for r in list_backends() if r["kind"] == "generator"}
    assert states["sam3d"]["state"] in ("missing_dependency", "needs_checkpoint")
    assert states["3dmood"]["state"] == "missing_dependency" and states["3dmood"]["detail"] == "opendet3d"
    assert states["labelany3d"]["state"] in ("missing_dependency", "needs_checkpoint")
    assert states["detany3d"]["state"] == "needs_checkpoint"
    assert "candidates.detany3d.repo_dir" in states["detany3d"]["detail"]
    for name in ("ransac_pca", "prior_fit", "mesh_complete"):
        assert states[name]["state"] == "ready"


def test_detany3d_checkout_without_its_code_is_missing_dependency(tmp_path):
    for f in ("cfg.yaml", "w.pth"):
        (tmp_path / f).write_text("x")
    cfg = DetAny3dConfig(repo_dir=str(tmp_path), config=str(tmp_path / "cfg.yaml"), checkpoint=str(tmp_path / "w.pth"))
    st = DetAny3dGenerator.status(cfg)
    assert st.state is BackendState.missing_dependency and "wrap_model.py" in st.detail
    with pytest.raises(RuntimeError, match="needs a checkpoint"):
        DetAny3dGenerator(DetAny3dConfig()).require_ready()


# -- SAM-3D -----------------------------------------------------------------------------------------
def test_sam3d_point_map_is_pytorch3d_convention():
    depth = np.full((4, 6), 2.0, dtype=np.float32)
    depth[0, 0] = 0.0
    Kd = np.array([[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1.0]])
    pm = sam3d_pointmap(depth, Kd)
    assert pm.shape == (4, 6, 3) and pm.dtype == np.float32 and np.isnan(pm[0, 0]).all()
    # Pixel (col 5, row 3): ours x = (5 - 2.5) / 5 * 2 = 1.0, y = (3 - 1.5) / 5 * 2 = 0.6; PyTorch3D negates both.
    assert np.allclose(pm[3, 5], [-1.0, -0.6, 2.0])


def _fabricated_sam3d_output(mesh: trimesh.Trimesh, scale_error: float = 1.0) -> dict:
    """SAM 3D's output for a mesh we know in our camera frame: the y-up object mesh and a layout that
    places it there (quaternion w, x, y, z; translation; scale), optionally with its scale off."""
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    Rq = trimesh.transformations.quaternion_matrix(q)[:3, :3]
    t, s = np.array([0.1, -0.2, 3.1]), np.array([0.8, 0.8, 0.8])
    p3d = np.asarray(mesh.vertices) * CV_TO_P3D
    v_zup = ((p3d - t) @ Rq.T) / s
    glb = trimesh.Trimesh(v_zup @ Y_UP, mesh.faces, process=False)
    return {"glb": glb, "rotation": q[None, None], "translation": t[None], "scale": (s * scale_error)[None]}


def test_sam3d_layout_places_the_mesh_in_our_camera():
    mesh, gt, _ = chair()
    out = _fabricated_sam3d_output(mesh)
    V = sam3d_mesh_to_camera(out["glb"].vertices, out["rotation"], out["translation"], out["scale"])
    assert np.allclose(V, mesh.vertices, atol=1e-9)


def test_sam3d_generator_end_to_end_with_a_fabricated_pipeline(tmp_path):
    """fit_image with the model replaced by a stand-in that checks its inputs and answers as SAM 3D does
    (its scale 25% off: the depth alignment fixes it)."""
    mesh, gt, _ = chair()
    rgb = np.zeros((H, W, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "img.png")
    S = visible_surface(mesh, K, (W, H), 30000)
    depth = np.zeros((H, W), dtype=np.float32)
    uv = np.rint(S @ K.T / S[:, 2:])[:, :2].astype(int)
    depth[uv[:, 1], uv[:, 0]] = S[:, 2]
    proj = project_boxes(gt[0][None], gt[1][None], gt[2][None], K, (W, H)).unclipped_xyxy[0]
    m = np.zeros((H, W), dtype=bool)
    m[uv[:, 1], uv[:, 0]] = True
    from pycocotools import mask as mask_utils

    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))["counts"].decode()
    obj = {"annotation_id": "synth:1", "image_id": "synth:0", "shard": 0, "category_id": "chair",
           "bbox_xyxy": proj.tolist(), "mask_rle": rle}
    ctx = ImageContext({"file_path": str(tmp_path / "img.png"), "width": W, "height": H},
                       {"working_width": W, "working_height": H}, depth, K, G, {"synth:1": m}, {"synth:1": proj}, None)
    seen = {}

    def fake_pipeline(image, mask, seed=None, pointmap=None):
        seen.update(image=image.shape, mask=(mask.shape, mask.dtype), pointmap=tuple(pointmap.shape), seed=seed)
        j, i = uv[0, 1], uv[0, 0]
        z = depth[j, i]
        ours = np.array([(i - K[0, 2]) / K[0, 0] * z, (j - K[1, 2]) / K[1, 1] * z, z])
        assert np.allclose(np.asarray(pointmap[j, i]), ours * CV_TO_P3D, atol=1e-5)
        return _fabricated_sam3d_output(mesh, scale_error=1.25)

    gen = Sam3dGenerator()
    gen.model = fake_pipeline
    box_only = dict(obj, annotation_id="synth:2", mask_rle=None)
    fits = gen.fit_image(ctx, [target(S, obj), target(S, box_only)])
    assert seen["image"] == (H, W, 3) and seen["mask"] == ((H, W), np.dtype(bool)) and seen["pointmap"] == (H, W, 3)
    assert fits[1] is None  # mask-prompted: no candidate without a mask
    assert iou(fits[0], gt) >= 0.9, fits[0].diagnostics
    assert fits[0].diagnostics["mesh_scale"] == pytest.approx(1 / 1.25, rel=0.05)


# -- 3D-MOOD ----------------------------------------------------------------------------------------
def test_3dmood_detections_are_matched_by_iou_and_converted():
    boxes = [(np.array([-1.0, 0.5, 4.0]), np.array([0.5, 0.9, 1.2]), upright_rotation(G, 0.3)),
             (np.array([1.0, 0.6, 5.0]), np.array([0.4, 0.4, 0.6]), upright_rotation(G, 1.1)),
             (np.array([0.1, 0.4, 3.5]), np.array([0.3, 0.5, 0.3]), upright_rotation(G, 0.0))]
    cats = ["chair", "box", "box"]
    xyxy = np.array([project_boxes(c[None], d[None], R[None], K, (W, H)).unclipped_xyxy[0] for c, d, R in boxes])
    objs = [target(np.zeros((3, 3)), {"annotation_id": f"a{i}", "category_id": cats[i], "bbox_xyxy": xyxy[i].tolist()})
            for i in range(3)]
    prompts = text_prompts(objs)
    assert prompts == ["box", "chair"]

    def det(c, d, R):  # vis4d's OpenCV box: x, y, z, w, l, h, quaternion w, x, y, z
        return np.r_[c, d[0], d[2], d[1], matrix_to_quat(R)]

    boxes3d = np.array([det(*boxes[1]), det(*boxes[0]), det(*boxes[2]), det(*boxes[2])])
    boxes2d = np.array([xyxy[1] + 3.0, xyxy[0] - 2.0, xyxy[2] + 1.0, xyxy[2]])
    scores = np.array([0.8, 0.7, 0.6, 0.05])  # the exact duplicate scores below the threshold
    class_ids = np.array([0, 1, 1, 0])  # the third says "chair" for a box: not matched with same_category
    gen = Mood3dGenerator(Mood3dConfig())
    fits = gen.fits_of_output({"boxes": boxes2d, "boxes3d": boxes3d, "scores": scores, "class_ids": class_ids},
                              prompts, objs)
    assert fits[2] is None
    assert iou(fits[0], boxes[0]) > 0.999 and iou(fits[1], boxes[1]) > 0.999
    assert fits[0].diagnostics["score"] == 0.7 and fits[0].diagnostics["match_iou2d"] > 0.9
    loose = Mood3dGenerator(Mood3dConfig(same_category=False)).fits_of_output(
        {"boxes": boxes2d, "boxes3d": boxes3d, "scores": scores, "class_ids": class_ids}, prompts, objs)
    assert loose[2] is not None and iou(loose[2], boxes[2]) > 0.999


# -- DetAny3D ---------------------------------------------------------------------------------------
def test_detany3d_inputs_and_outputs():
    Wi, Hi = 650, 470  # resized to 896 x 648 -> cropped to 896 x 644 (multiples of 14)
    rgb = np.full((Hi, Wi, 3), 128, dtype=np.uint8)
    Ko = np.array([[520.0, 0.0, 324.5], [0.0, 520.0, 234.5], [0.0, 0.0, 1.0]])
    gt = (np.array([0.4, 0.3, 3.0]), np.array([0.5, 0.8, 1.1]), upright_rotation(G, 0.7))
    box = project_boxes(gt[0][None], gt[1][None], gt[2][None], Ko, (Wi, Hi)).unclipped_xyxy
    inp = detany3d_inputs(rgb, box, 896)
    assert inp.image.shape == (3, 896, 896) and inp.size[0] % 14 == 0 and inp.size[1] % 14 == 0
    assert inp.offset[1] > 0  # the crop removed rows
    assert np.allclose(inp.image[:, 10, 10], (128 - np.array([123.675, 116.28, 103.53])) / np.array(
        [58.395, 57.12, 57.375]), atol=1e-5) and np.all(inp.image[:, -1, -1] == 0)
    # The model's pixels of a 3D point are the box transform of its original pixels: one camera, two pixel grids.
    inp_K = Ko.copy()
    inp_K[:2, :2] *= inp.scale
    inp_K[0, 2] = (Ko[0, 2] + 0.5) * inp.scale - 0.5 - inp.offset[0]
    inp_K[1, 2] = (Ko[1, 2] + 0.5) * inp.scale - 0.5 - inp.offset[1]
    assert np.allclose(inp.K_to_original(inp_K), Ko)
    corners = box_corners(*gt)
    uvm = (corners @ inp_K.T)[:, :2] / corners[:, 2:]
    assert np.allclose(inp.boxes[0], [uvm[:, 0].min(), uvm[:, 1].min(), uvm[:, 0].max(), uvm[:, 1].max()], atol=1e-6)

    # A fabricated answer: the box as DetAny3D writes it (local x spans w, z spans l), in the camera of the
    # K it predicted (10% shorter focal than ours, at the model's pixels).
    K_pred = inp_K.copy()
    K_pred[0, 0] *= 0.9
    K_pred[1, 1] *= 0.9
    c_m, d_m, R_m = rebase_boxes_intrinsics(*gt, inp.K_to_original(inp_K), inp.K_to_original(K_pred))
    Rd = np.stack([-R_m[:, 2], R_m[:, 1], R_m[:, 0]], -1)
    decoded = np.r_[c_m, d_m, 0.0][None]
    fits = DetAny3dGenerator().fits_of_output({"boxes3d": decoded, "rot_mats": Rd[None], "K": K_pred}, inp, Ko)
    assert iou(fits[0], gt) > 0.999
    assert fits[0].diagnostics["pred_fx_px"] == pytest.approx(0.9 * Ko[0, 0])


# -- LabelAny3D -------------------------------------------------------------------------------------
def test_labelany3d_crop_is_the_masked_square_around_the_box():
    rgb = np.zeros((100, 120, 3), dtype=np.uint8)
    rgb[30:50, 40:80] = (200, 10, 10)
    mask = np.zeros((100, 120), dtype=bool)
    mask[30:50, 40:80] = True
    crop, (sx, sy, side) = object_crop(rgb, mask, np.array([39.5, 29.5, 79.5, 49.5]), 0.1, 64)
    assert crop.shape == (64, 64, 4) and side == pytest.approx(48.0)
    assert (sx, sy) == pytest.approx((35.5, 15.5))
    assert crop[32, 32, 3] == 255 and tuple(crop[32, 32, :3]) == (200, 10, 10)
    assert crop[2, 32, 3] == 0 and crop[2, 32, :3].sum() == 0  # above the object: transparent


def test_labelany3d_places_a_canonical_mesh_on_the_depth():
    mesh, gt, zup = chair(yaw=2.2)
    S = visible_surface(mesh, K, (W, H), 30000)
    # TRELLIS's frame is normalised: the model's mesh comes at unit size, centred, z up, not turned.
    ext = zup.vertices.max(0) - zup.vertices.min(0)
    canon = trimesh.Trimesh((zup.vertices - 0.5 * (zup.vertices.max(0) + zup.vertices.min(0))) / ext.max(), zup.faces,
                            process=False)
    V, diag = place_canonical_mesh(canon, S, K, (W, H), G, yaw_steps=12, iterations=20)
    from datagen.lifting.mesh_box import gravity_aligned_box

    assert iou(gravity_aligned_box(V, G), gt) >= 0.85, diag
    assert LabelAny3dGenerator.checkpoint_keys == ("trellis_model",)
