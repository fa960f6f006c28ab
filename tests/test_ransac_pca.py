"""ransac_pca and tight_pca_baseline on crafted point clouds, depth maps and synth scenes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datagen.geometry import (
    gravity_aligned_frame,
    gravity_from_roll_pitch,
    iou_3d,
    upright_rotation,
    yaw_about_gravity,
)
from datagen.lifting import (
    BaselineConfig,
    ObjectPoints,
    ObjectPointsConfig,
    RansacPcaConfig,
    extract_object_points,
    fit_ransac_pca,
    fit_tight_pca_baseline,
)


def _yaw_err_deg(a: float, b: float) -> float:
    """Yaw difference modulo 90° (a rectangle's axes), in [0, 45]."""
    d = (np.rad2deg(a - b) + 45.0) % 90.0 - 45.0
    return abs(d)


def _box_face_points(
    dims: np.ndarray, yaw: float, g: np.ndarray, center_cam: np.ndarray, faces: list[str], n_per_face: int,
    noise_m: float, rng: np.random.Generator,
) -> np.ndarray:
    """Points on chosen faces of an upright box. faces from {'+x','-x','+z','-z','top'}; dims (W,H,L)."""
    W, H, L = dims
    ext = np.array([L, H, W])
    pts = []
    for f in faces:
        p = (rng.random((n_per_face, 3)) - 0.5) * ext
        if f == "top":
            p[:, 1] = -H / 2  # local y is down, so the top is at -H/2
        else:
            ax = {"x": 0, "z": 2}[f[1]]
            p[:, ax] = (0.5 if f[0] == "+" else -0.5) * ext[ax]
        pts.append(p)
    local = np.concatenate(pts)
    R = upright_rotation(g, yaw)
    return local @ R.T + center_cam + rng.normal(0, noise_m, local.shape)


def _visible_faces(R: np.ndarray, center: np.ndarray) -> list[str]:
    """The side faces whose outward normal points towards the camera (at the origin)."""
    out = []
    for name, ax, s in [("+x", 0, 1), ("-x", 0, -1), ("+z", 2, 1), ("-z", 2, -1)]:
        if (s * R[:, ax]) @ (-center) > 0:
            out.append(name)
    return out


def _obj(points: np.ndarray) -> ObjectPoints:
    return ObjectPoints(points=points, anchors=points[:256], n_points=len(points), occlusion_ratio=0.0, source="mask")


@pytest.mark.parametrize("yaw_deg", [10.0, 35.0, 62.0])
@pytest.mark.parametrize("n_faces", [1, 2])
def test_ransac_recovers_yaw_and_footprint_from_l_and_i_shapes(yaw_deg: float, n_faces: int) -> None:
    rng = np.random.default_rng(int(yaw_deg) * 10 + n_faces)
    g = gravity_from_roll_pitch(np.deg2rad(3.0), np.deg2rad(12.0))
    dims = np.array([0.6, 0.8, 1.2])  # W, H, L
    center_w = np.array([0.3, 0.9, 3.5])  # gravity-aligned frame: 0.9 m below the camera, 3.5 m ahead
    center = gravity_aligned_frame(g).T @ center_w
    yaw = np.deg2rad(yaw_deg)
    R = upright_rotation(g, yaw)
    vis = _visible_faces(R, center)
    assert len(vis) == 2
    # One face: the one seen most frontally; plus the top, which a downward-looking camera sees.
    if n_faces == 1:
        normals = {"+x": R[:, 0], "-x": -R[:, 0], "+z": R[:, 2], "-z": -R[:, 2]}
        vis = [max(vis, key=lambda f: normals[f] @ (-center) / np.linalg.norm(center))]
        faces = vis + ["top"]
    else:
        faces = vis
    P = _box_face_points(dims, yaw, g, center, faces, 600, 0.005, rng)
    fit = fit_ransac_pca(_obj(P), g, RansacPcaConfig(), np.random.default_rng(0))

    assert _yaw_err_deg(float(yaw_about_gravity(fit.R, g)), yaw) < 3.0
    np.testing.assert_allclose(fit.R[:, 1], g, atol=1e-9)  # upright
    gt = np.sort(dims[[0, 2]])
    got = np.sort(fit.dimensions[[0, 2]])
    np.testing.assert_allclose(got, gt, rtol=0.1)
    assert abs(fit.dimensions[1] - dims[1]) < 0.1 * dims[1]
    assert fit.dimensions[0] <= fit.dimensions[2]  # canonical: W <= L
    iou = iou_3d(fit.center[None], fit.dimensions[None], fit.R[None], center[None], dims[None], R[None])[0]
    assert iou > 0.7
    assert fit.diagnostics["n_visible_faces"] >= 1


def test_ransac_grows_a_single_face_away_from_the_camera() -> None:
    """Only a front face, no top: the hidden depth is grown to min_aspect, behind the face."""
    rng = np.random.default_rng(3)
    g = np.array([0.0, 1.0, 0.0])
    dims = np.array([0.5, 1.0, 1.0])
    center = np.array([0.0, 0.5, 4.0])
    P = _box_face_points(dims, 0.0, g, center, ["-z"], 800, 0.003, rng)
    cfg = RansacPcaConfig()
    fit = fit_ransac_pca(_obj(P), g, cfg, np.random.default_rng(0))
    assert fit.diagnostics["grown_thin_side"] == 1.0
    assert fit.dimensions[0] == pytest.approx(cfg.min_aspect * 1.0, rel=0.1)
    # The visible face is at z = 3.75; the box lies behind it.
    assert fit.center[2] > 3.75


def test_ransac_extends_to_the_floor_when_close() -> None:
    rng = np.random.default_rng(4)
    g = np.array([0.0, 1.0, 0.0])
    dims = np.array([0.5, 0.6, 0.8])
    center = np.array([0.2, 1.2, 3.0])  # bottom at y = 1.5
    P = _box_face_points(dims, 0.4, g, center, ["-z", "+x", "top"], 500, 0.003, rng)
    P = P[P[:, 1] < 1.45]  # the lowest 5 cm are missing (erosion, occlusion)
    floor = (g, 1.5)
    cfg = RansacPcaConfig()
    no_floor = fit_ransac_pca(_obj(P), g, cfg, np.random.default_rng(0))
    with_floor = fit_ransac_pca(_obj(P), g, cfg, np.random.default_rng(0), floor=floor)
    assert with_floor.diagnostics["floor_contact"] == 1.0
    assert no_floor.diagnostics["floor_contact"] == 0.0
    assert with_floor.dimensions[1] == pytest.approx(0.6, abs=0.015)
    assert no_floor.dimensions[1] < 0.57
    # A floor far below (object on a table) does not stretch the box.
    far = fit_ransac_pca(_obj(P), g, cfg, np.random.default_rng(0), floor=(g, 2.3))
    assert far.diagnostics["floor_contact"] == 0.0


def test_ransac_is_deterministic_given_the_rng() -> None:
    rng = np.random.default_rng(5)
    g = np.array([0.0, 1.0, 0.0])
    P = _box_face_points(np.array([0.4, 0.5, 0.9]), 0.7, g, np.array([0.0, 1.0, 3.0]), ["-z", "-x", "top"], 700,
                         0.005, rng)
    a = fit_ransac_pca(_obj(P), g, RansacPcaConfig(), np.random.default_rng(11))
    b = fit_ransac_pca(_obj(P), g, RansacPcaConfig(), np.random.default_rng(11))
    np.testing.assert_array_equal(a.center, b.center)
    np.testing.assert_array_equal(a.R, b.R)


# ----------------------------------------------------------------------------- baseline


def _render_room_with_box(w: int = 160, h: int = 120) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Level camera 1.2 m above a floor, wall at z = 6 m, a box standing on the floor at z ~ 3.5 m."""
    f = 150.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1)  # z = 1 rays
    t_wall = np.full(u.shape, 6.0)
    with np.errstate(divide="ignore"):
        t_floor = np.where(d[..., 1] > 0, 1.2 / d[..., 1], np.inf)
    lo, hi = np.array([-0.4, 0.6, 3.3]), np.array([0.3, 1.2, 3.8])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - 0.0) / d, (hi - 0.0) / d
    tn = np.nanmax(np.minimum(t1, t2), axis=-1)
    tf = np.nanmin(np.maximum(t1, t2), axis=-1)
    t_box = np.where((tf >= tn) & (tn > 0), tn, np.inf)
    depth = np.minimum(np.minimum(t_wall, t_floor), t_box).astype(np.float32)
    obj_mask = t_box <= np.minimum(t_wall, t_floor)
    return depth, K, (lo, hi, obj_mask)


def test_baseline_returns_a_canonical_upright_box() -> None:
    depth, K, (lo, hi, m) = _render_room_with_box()
    rows, cols = np.nonzero(m)
    box = np.array([cols.min(), rows.min(), cols.max(), rows.max()], dtype=np.float64)
    fit = fit_tight_pca_baseline(depth, K, box, BaselineConfig(), np.array([0.0, 1.0, 0.0]))
    assert fit.dimensions[0] <= fit.dimensions[2]
    np.testing.assert_allclose(fit.R[:, 1], [0, 1, 0], atol=1e-9)
    assert np.all(fit.dimensions > 0)
    with pytest.raises(ValueError, match="too few points"):
        fit_tight_pca_baseline(np.zeros_like(depth), K, box, BaselineConfig())


def test_box_only_ransac_beats_baseline_on_crafted_room() -> None:
    depth, K, (lo, hi, m) = _render_room_with_box()
    rows, cols = np.nonzero(m)
    box = np.array([cols.min() - 2, rows.min() - 2, cols.max() + 2, rows.max() + 2], dtype=np.float64)
    g = np.array([0.0, 1.0, 0.0])
    gt = ((lo + hi) / 2, np.array([hi[2] - lo[2], hi[1] - lo[1], hi[0] - lo[0]]), np.eye(3))
    obj = extract_object_points(depth, K, box, None, None, ObjectPointsConfig(), np.random.default_rng(0), gravity=g)
    fit = fit_ransac_pca(obj, g, RansacPcaConfig(), np.random.default_rng(0), floor=(g, 1.2))
    base = fit_tight_pca_baseline(depth, K, box, BaselineConfig(), g)

    def iou(f):
        return float(iou_3d(f.center[None], f.dimensions[None], f.R[None], gt[0][None], gt[1][None], gt[2][None])[0])

    # A level camera sees the front face and ~4 rows of the top: the depth is mostly unobserved
    # (grown to min_aspect), so the bar is the baseline, which also takes floor and wall.
    assert iou(fit) > 0.35
    assert iou(fit) > iou(base) + 0.15
    assert fit.diagnostics["floor_contact"] == 1.0


# ----------------------------------------------------------------------------- synth scenes


def _load_synth(root):
    from PIL import Image
    from pycocotools import mask as mask_utils

    om = json.loads((root / "omni3d.json").read_text())
    imgs = {im["id"]: im for im in om["images"]}
    for a in om["annotations"]:
        im = imgs[a["image_id"]]
        depth = np.asarray(Image.open(root / im["file_path"].replace("images", "depth")), dtype=np.float32) / 1000.0
        yield a, im, depth, mask_utils.decode(a["segmentation"]).astype(bool)


def test_synth_scenes_quality(tmp_path) -> None:
    synth = pytest.importorskip("datagen.synth")
    if not hasattr(synth, "generate_scenes"):
        pytest.skip("datagen.synth.generate_scenes not available yet")
    synth.generate_scenes(tmp_path, 4, 7, width=320, height=240)
    pc, rc, bc = ObjectPointsConfig(), RansacPcaConfig(), BaselineConfig()
    res: dict[str, list[float]] = {"mask": [], "box": [], "base": []}
    for a, im, depth, m in _load_synth(tmp_path):
        K, g = np.asarray(im["K"]), np.asarray(im["gravity_cam"])
        # bbox2D_tight is in pixel-edge coordinates; the lifting takes pixel-centre boxes.
        box = np.asarray(a["bbox2D_tight"]) + np.array([0.5, 0.5, -0.5, -0.5])
        gt = [np.asarray(a[k], dtype=np.float64)[None] for k in ("center_cam", "dimensions", "R_cam")]
        for src in ("mask", "box"):
            try:
                obj = extract_object_points(depth, K, box, m if src == "mask" else None, None, pc,
                                            np.random.default_rng(a["id"]), gravity=g)
                f = fit_ransac_pca(obj, g, rc, np.random.default_rng(a["id"]))
                res[src].append(float(iou_3d(f.center[None], f.dimensions[None], f.R[None], *gt)[0]))
            except ValueError:
                res[src].append(0.0)
        try:
            f = fit_tight_pca_baseline(depth, K, box, bc, g)
            res["base"].append(float(iou_3d(f.center[None], f.dimensions[None], f.R[None], *gt)[0]))
        except ValueError:
            res["base"].append(0.0)
    med = {k: float(np.median(v)) for k, v in res.items()}
    share = {k: float(np.mean(np.asarray(v) >= 0.5)) for k, v in res.items()}
    # Before translation / rotation refinement; bars are loose, the report has the real numbers.
    assert med["mask"] >= 0.3, med
    assert med["box"] > med["base"], med
    assert share["box"] >= share["base"], share


# ----------------------------------------------------------------------------- the 2D box as a constraint

_K600 = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def _viewed(points: np.ndarray, center: np.ndarray, dims: np.ndarray, R: np.ndarray) -> ObjectPoints:
    """Points with the view they came from: the GT box's projected 2D box at 640 x 480."""
    from datagen.geometry.camera import project_boxes

    box = project_boxes(center[None], dims[None], R[None], _K600, (640, 480)).clipped_xyxy[0]
    return ObjectPoints(points=points, anchors=points[:256], n_points=len(points), occlusion_ratio=0.0,
                        source="mask", box_xyxy=box, K=_K600, image_size=(640, 480))


def test_frustum_growth_recovers_the_hidden_depth_from_the_2d_box() -> None:
    """Only the front face is seen; the camera looks down on the box, so its far top edge is the
    2D box's top edge: growing the hidden depth until the projection fills the 2D box recovers it,
    where min_aspect alone (no view) can only guess 0.3 x the width."""
    rng = np.random.default_rng(7)
    g = np.array([0.0, 1.0, 0.0])
    dims = np.array([0.8, 0.6, 1.0])  # W (depth here), H, L
    center = np.array([0.2, 0.9, 4.0])  # top at y = 0.6 m below the camera
    R = upright_rotation(g, 0.0)
    P = _box_face_points(dims, 0.0, g, center, ["-z"], 800, 0.003, rng)
    cfg = RansacPcaConfig()
    with_view = fit_ransac_pca(_viewed(P, center, dims, R), g, cfg, np.random.default_rng(0))
    blind = fit_ransac_pca(_obj(P), g, cfg, np.random.default_rng(0))
    assert with_view.dimensions[0] == pytest.approx(0.8, rel=0.1)
    assert blind.dimensions[0] == pytest.approx(cfg.min_aspect * 1.0, rel=0.1)
    assert with_view.diagnostics["frustum_gain"] > 0
    iou = iou_3d(with_view.center[None], with_view.dimensions[None], with_view.R[None], center[None], dims[None],
                 R[None])[0]
    assert iou > 0.8


def test_frustum_growth_brings_lost_legs_back_down_to_the_box_bottom() -> None:
    """The lowest 40 % of the object has no points (thin legs lost in cleaning): the bottom grows
    until the projection reaches the 2D box's bottom, never below the floor."""
    rng = np.random.default_rng(8)
    g = np.array([0.0, 1.0, 0.0])
    dims = np.array([0.6, 0.8, 0.9])
    center = np.array([-0.2, 0.8, 3.5])  # bottom at y = 1.2
    R = upright_rotation(g, 0.3)
    P = _box_face_points(dims, 0.3, g, center, ["-z", "-x", "top"], 600, 0.003, rng)
    P = P[P[:, 1] < 0.88]  # the box spans y in [0.4, 1.2]; the legs below 0.88 m are gone
    cfg = RansacPcaConfig()
    fit = fit_ransac_pca(_viewed(P, center, dims, R), g, cfg, np.random.default_rng(0), floor=(g, 1.2))
    blind = fit_ransac_pca(_obj(P), g, cfg, np.random.default_rng(0), floor=(g, 1.2))
    assert blind.dimensions[1] < 0.55  # too far above the floor to snap
    assert fit.dimensions[1] == pytest.approx(0.8, abs=0.03)
    assert fit.center[1] + 0.5 * fit.dimensions[1] <= 1.2 + 1e-6  # not below the floor
    assert fit.diagnostics["frustum_bottom_m"] > 0.2


def test_thin_side_grows_when_the_2d_box_allows_the_min_aspect_depth() -> None:
    """Only a face is seen and the 2D box is the face's own outline (a headboard seen from behind
    hides the bed): the depth is unknown. The face's top is just below the camera, so a hidden
    depth of metres would overshoot the 2D box's top by a few px but the min_aspect depth would
    not: the thin side grows (it stayed a 2 cm slab when the bound was probed at the growth limit)."""
    rng = np.random.default_rng(10)
    g = np.array([0.0, 1.0, 0.0])
    face = np.array([0.02, 1.0, 1.0])
    center = np.array([0.1, 0.6, 3.76])  # top 0.1 m below the camera, the face at z = 3.75
    R = upright_rotation(g, 0.0)
    P = _box_face_points(face, 0.0, g, center, ["-z"], 800, 0.003, rng)
    cfg = RansacPcaConfig()
    fit = fit_ransac_pca(_viewed(P, center, face, R), g, cfg, np.random.default_rng(0))
    assert fit.diagnostics["grown_thin_side"] == 1.0
    assert fit.dimensions[0] == pytest.approx(cfg.min_aspect * 1.0, rel=0.15)


def test_frustum_growth_never_overshoots_the_2d_box() -> None:
    """A complete L-shaped view already fills the 2D box: nothing grows, and the thin-side prior
    does not push the projection past the box either."""
    rng = np.random.default_rng(9)
    g = np.array([0.0, 1.0, 0.0])
    dims = np.array([0.2, 0.7, 1.2])  # a thin shelf: W / L = 0.17 < min_aspect
    center = np.array([0.3, 0.8, 4.0])
    R = upright_rotation(g, 0.5)
    P = _box_face_points(dims, 0.5, g, center, _visible_faces(R, center) + ["top"], 600, 0.002, rng)
    fit = fit_ransac_pca(_viewed(P, center, dims, R), g, RansacPcaConfig(), np.random.default_rng(0))
    assert fit.diagnostics["grown_thin_side"] == 0.0
    assert fit.dimensions[0] == pytest.approx(0.2, abs=0.05)


# ----------------------------------------------------------------------------- round objects


def _cylinder_near_side(center: np.ndarray, radius: float, height: float, n: int, noise_m: float,
                        rng: np.random.Generator) -> np.ndarray:
    """Points on the camera-facing half of an upright cylinder (gravity = +y), camera at the origin."""
    toward_cam = np.arctan2(-center[2], -center[0])
    a = toward_cam + rng.uniform(-0.5 * np.pi, 0.5 * np.pi, n)
    y = center[1] + rng.uniform(-0.5, 0.5, n) * height
    p = np.column_stack([center[0] + radius * np.cos(a), y, center[2] + radius * np.sin(a)])
    return p + rng.normal(0.0, noise_m, p.shape)


@pytest.mark.parametrize("radius", [0.06, 0.2, 0.35])
def test_round_object_gets_the_circle_square_not_the_visible_half(radius: float) -> None:
    """A can seen from the side shows a half-cylinder: a rectangle edge fits none of it, the circle
    recovers the full 2r x 2r footprint (and beats the rectangle fit with round_fit off)."""
    rng = np.random.default_rng(int(radius * 100))
    g = np.array([0.0, 1.0, 0.0])
    center = np.array([0.4, 0.7, 3.0])
    dims = np.array([2 * radius, 0.5, 2 * radius])
    P = _cylinder_near_side(center, radius, 0.5, 900, 0.002, rng)
    R = upright_rotation(g, 0.0)
    fit = fit_ransac_pca(_viewed(P, center, dims, R), g, RansacPcaConfig(), np.random.default_rng(0))
    rect = fit_ransac_pca(_viewed(P, center, dims, R), g, RansacPcaConfig(round_fit=False), np.random.default_rng(0))
    assert fit.diagnostics["round"] == 1.0
    np.testing.assert_allclose(fit.dimensions[[0, 2]], 2 * radius, rtol=0.12)
    foot = np.array([fit.center[0], fit.center[2]])
    assert np.linalg.norm(foot - center[[0, 2]]) < 0.15 * radius + 0.01
    # A cylinder's box has no preferred yaw: each fit is scored against the GT turned to its own yaw.
    ious = [iou_3d(f.center[None], f.dimensions[None], f.R[None], center[None], dims[None], f.R[None])[0]
            for f in (fit, rect)]
    assert rect.diagnostics["round"] == 0.0 and ious[0] > 0.75 and ious[0] > ious[1] + 0.05, ious


def test_boxes_stay_rectangles_and_a_circle_wider_than_the_2d_box_is_refused() -> None:
    rng = np.random.default_rng(3)
    g = np.array([0.0, 1.0, 0.0])
    dims = np.array([0.6, 0.8, 1.2])
    center = np.array([0.3, 0.9, 3.5])
    R = upright_rotation(g, 0.6)
    P = _box_face_points(dims, 0.6, g, center, _visible_faces(R, center), 500, 0.004, rng)
    fit = fit_ransac_pca(_viewed(P, center, dims, R), g, RansacPcaConfig(), np.random.default_rng(0))
    assert fit.diagnostics["round"] == 0.0
    # A real arc of radius 0.3 m, but the 2D box says the object is only ~0.2 m wide.
    cyl_c = np.array([0.0, 0.7, 3.0])
    P = _cylinder_near_side(cyl_c, 0.3, 0.5, 900, 0.002, np.random.default_rng(4))
    narrow = _viewed(P, cyl_c, np.array([0.2, 0.5, 0.2]), upright_rotation(g, 0.0))
    fit = fit_ransac_pca(narrow, g, RansacPcaConfig(), np.random.default_rng(0))
    loose = fit_ransac_pca(narrow, g, RansacPcaConfig(round_max_width_ratio=10.0), np.random.default_rng(0))
    assert fit.diagnostics["round"] == 0.0 and loose.diagnostics["round"] == 1.0


def test_boundary_compensation_gives_back_the_outline_the_points_lost() -> None:
    """Points of a box seen as an L-shape, with its outline eroded by 4 px (2.7 cm at 4 m): the fit
    is ~5 cm short per footprint axis without compensation and within 2.5 cm with it."""
    rng = np.random.default_rng(12)
    g = np.array([0.0, 1.0, 0.0])
    dims = np.array([0.6, 0.8, 1.0])
    center = np.array([0.3, 0.6, 4.0])
    R = upright_rotation(g, 0.5)
    lost = 4 * 4.0 / 600.0
    P = _box_face_points(dims - 2 * lost, 0.5, g, center, _visible_faces(R, center), 600, 0.002, rng)
    P = P[P[:, 1] > center[1] - 0.5 * dims[1] + lost]  # nothing within `lost` of the top
    obj = _viewed(P, center, dims, R)
    obj.boundary_px = 4.0
    fits = {on: fit_ransac_pca(obj, g, RansacPcaConfig(boundary_compensation=on, frustum_growth=False),
                               np.random.default_rng(0)) for on in (True, False)}
    np.testing.assert_allclose(fits[True].dimensions[[0, 2]], dims[[0, 2]], atol=0.025)
    assert np.all(fits[False].dimensions[[0, 2]] < dims[[0, 2]] - 0.04)
    assert fits[True].diagnostics["boundary_margin_m"] == pytest.approx(lost, rel=0.1)  # at the points' depth
