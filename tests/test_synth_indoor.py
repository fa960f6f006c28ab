"""`synth --preset indoor`: real-shaped furniture in furnished rooms, a tilted handheld camera and a
structured-light (Kinect-like) sensor. Asserts the preset's properties on rendered scenes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pycocotools import mask as mask_utils

from datagen.synth import generate_scenes
from datagen.synth.furniture import CLUTTER, INDOOR_CATEGORY_BY_NAME
from datagen.synth.noise import dense_depth_noise, projector_shadow
from datagen.synth.presets import DepthNoise, get_preset
from datagen.synth.rooms import sample_room_scene
from datagen.synth.shapes import build_object, draw_size
from datagen.synth.writer import write_dataset

pytestmark = pytest.mark.filterwarnings(
    "ignore:__array__ implementation doesn't accept a copy:DeprecationWarning"
)

W, H = 320, 240
N_SCENES = 6
PRESET = get_preset("indoor")


def _files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "synth_summary.json"}


def _depth(out: Path, img: dict) -> np.ndarray:
    return np.array(Image.open(out / "depth" / f"{Path(img['file_path']).stem}.png")).astype(np.float64) / 1000.0


def _mask(a: dict) -> np.ndarray:
    return mask_utils.decode(a["segmentation"]).astype(bool)


@pytest.fixture(scope="module")
def indoor(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("indoor")
    return out, generate_scenes(out, N_SCENES, seed=4, preset="indoor", width=W, height=H)


@pytest.fixture(scope="module")
def indoor_clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("indoor_clean")
    write_dataset(out, N_SCENES, seed=4, preset="indoor", width=W, height=H, depth_noise=False)
    return out


def test_deterministic_per_seed(tmp_path: Path, indoor: tuple[Path, dict]) -> None:
    out, _ = indoor
    again = tmp_path / "again"
    generate_scenes(again, N_SCENES, seed=4, preset="indoor", width=W, height=H)
    a, b = _files(out), _files(again)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]]
    other = tmp_path / "other"
    generate_scenes(other, N_SCENES, seed=5, preset="indoor", width=W, height=H)
    c = _files(other)
    assert c["omni3d.json"] != a["omni3d.json"] and c["depth/000001.png"] != a["depth/000001.png"]


def test_categories_and_clutter_never_annotated(indoor: tuple[Path, dict]) -> None:
    out, summary = indoor
    o3 = json.loads((out / "omni3d.json").read_text())
    names = {c["name"] for c in o3["categories"]}
    # Variants share one label (floor / table lamp -> lamp; dining / coffee table -> table).
    assert {"bed", "dresser", "night stand", "lamp", "chair", "table", "sofa"} <= names
    assert not names & {c.name for c in CLUTTER}
    assert not names & {"floor lamp", "table lamp", "dining table", "coffee table"}
    assert summary["counts"]["clutter_placed"] > 0
    assert summary["counts"]["annotations"] == len(o3["annotations"]) >= 2 * N_SCENES
    # Floor pieces are cut by the view by at most half of their projected box (the stacked lamps
    # and monitors follow their host).
    cut = [a["truncation"] for a in o3["annotations"] if a["category_name"] not in ("lamp", "monitor")]
    assert max(cut) <= 0.5 + 1e-6 and any(t > 0.05 for t in cut)


def test_camera_is_a_tilted_handheld_one(indoor: tuple[Path, dict]) -> None:
    """Height 1.0-1.7 m, roll within +-15 deg, pitch within -5..15 deg; gravity in the files is the
    camera's true down."""
    rng = np.random.default_rng(0)
    rolls, pitches = [], []
    for _ in range(40):
        scene = sample_room_scene(rng, PRESET, W, H, PRESET.p_edge, PRESET.p_behind)
        cam = scene.camera
        assert 1.0 <= cam.C_w[2] <= 1.7
        rolls.append(cam.roll_deg)
        pitches.append(cam.pitch_deg)
    assert max(np.abs(rolls)) <= 15.0 and max(np.abs(rolls)) > 8.0  # the range is used, not just bounded
    assert -5.0 <= min(pitches) and max(pitches) <= 15.0
    out, _ = indoor
    o3 = json.loads((out / "omni3d.json").read_text())
    for img in o3["images"]:
        g = np.array(img["gravity_cam"])
        assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-6)
        assert np.degrees(np.arccos(np.clip(g[1], -1, 1))) <= np.hypot(15.0, 15.0) + 0.5


def test_furniture_is_built_from_parts() -> None:
    """A bed's box top is its headboard, above the mattress; a dresser's mirror (specular) stands on
    its top; a floor lamp's pole is a few cm thick under a wide shade."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        bed = INDOOR_CATEGORY_BY_NAME["bed"]
        m = build_object(bed, draw_size(bed, rng, None), rng)
        assert 0.9 <= m.size_uvz[2] <= 1.6
        # Most of the footprint (the mattress) ends well below the box's top (the headboard).
        v = m.vertices
        front = v[:, 1] > v[:, 1].min() + 0.3 * m.size_uvz[1]
        assert v[front, 2].max() < m.size_uvz[2] - 0.2

    dresser = INDOOR_CATEGORY_BY_NAME["dresser"]
    with_mirror = 0
    for _ in range(8):
        m = build_object(dresser, draw_size(dresser, rng, None), rng)
        if m.tri_specular is not None:
            with_mirror += 1
            z_spec = m.vertices[m.triangles[m.tri_specular].ravel(), 2]
            assert z_spec.min() > 0.65 and z_spec.max() <= m.size_uvz[2]
            assert m.size_uvz[2] >= 1.5 and m.size_uvz[1] <= 0.65  # tall and thin
    assert with_mirror >= 4

    lamp = INDOOR_CATEGORY_BY_NAME["floor lamp"]
    m = build_object(lamp, draw_size(lamp, rng, None), rng)
    r = np.hypot(m.vertices[:, 0], m.vertices[:, 1])
    pole = m.vertices[r <= 0.016, 2]  # the pole, 1-1.5 cm radius, from the base up into the shade
    assert pole.min() <= 0.05 and pole.max() >= 0.75 * m.size_uvz[2]
    assert r[m.vertices[:, 2] >= m.size_uvz[2] - 0.2].max() >= 0.12 and m.size_uvz[0] >= 0.25


def test_gt_boxes_hold_the_whole_piece(indoor_clean: Path) -> None:
    """GT boxes are gravity-aligned and enclose every measured point of the piece (headboards and
    mirrors included): the clean depth of an object's mask back-projects into its box."""
    o3 = json.loads((indoor_clean / "omni3d.json").read_text())
    images = {img["id"]: img for img in o3["images"]}
    checked = set()
    for a in o3["annotations"]:
        img = images[a["image_id"]]
        R, c = np.array(a["R_cam"]), np.array(a["center_cam"])
        assert abs(R[:, 1] @ np.array(img["gravity_cam"])) > 0.999
        K, depth = np.array(img["K"]), _depth(indoor_clean, img)
        rows, cols = np.nonzero(_mask(a) & (depth > 0))
        if len(rows) < 50:
            continue
        z = depth[rows, cols]
        p = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], -1)
        local = (p - c) @ R
        half = np.array(a["dimensions"])[[2, 1, 0]] / 2
        assert np.all(np.abs(local) <= half + 0.01, axis=1).mean() > 0.97, a["category_name"]
        checked.add(a["category_name"])
    assert len(checked) >= 4


def test_sensor_has_structured_light_holes(indoor: tuple[Path, dict], indoor_clean: Path) -> None:
    """Beside the quadratic axial noise: holes at depth edges, on mirrors and screens, and nothing
    measured beyond 8 m."""
    out, summary = indoor
    o3 = json.loads((out / "omni3d.json").read_text())
    clean_o3 = json.loads((indoor_clean / "omni3d.json").read_text())
    edge_holes, edge_px = 0, 0
    for img, img_c in zip(o3["images"], clean_o3["images"], strict=True):
        d, dc = _depth(out, img), _depth(indoor_clean, img_c)
        assert d.max() <= 8.0 + 1e-3
        assert not np.any((d > 0) & (dc > 8.0))
        step = np.zeros_like(dc, dtype=bool)
        step[:, 1:] |= np.abs(np.diff(dc, axis=1)) > 0.2
        step[1:, :] |= np.abs(np.diff(dc, axis=0)) > 0.2
        valid = dc > 0
        edge_px += int((step & valid).sum())
        edge_holes += int((step & valid & (d == 0)).sum())
    away = summary["depth_valid_share"]["mean"]
    assert edge_px > 0 and edge_holes / edge_px > (1.0 - away) + 0.2  # edges lose far more than the rest

    # A mirror / screen: a structured-light pattern does not come back from it.
    p = PRESET.depth_noise
    z = np.full((60, 60), 2.0)
    spec = np.zeros_like(z, dtype=bool)
    spec[10:50, 10:50] = True
    noisy = dense_depth_noise(z, np.ones_like(z), np.random.default_rng(1), p, albedo=np.full_like(z, 0.5),
                              specular=spec, fx=300.0)
    assert (noisy[spec] == 0).mean() > 0.8 and (noisy[~spec] == 0).mean() < 0.2
    # Dark surfaces lose more than bright ones.
    dark = dense_depth_noise(z, np.ones_like(z), np.random.default_rng(2), p, albedo=np.full_like(z, 0.02), fx=300.0)
    bright = dense_depth_noise(z, np.ones_like(z), np.random.default_rng(2), p, albedo=np.full_like(z, 0.6), fx=300.0)
    assert (dark == 0).mean() > (bright == 0).mean() + 0.3


def test_projector_shadow_falls_left_of_a_near_surface() -> None:
    """The projector 7.5 cm left of the camera: the wall just right of a near box gets no pattern.
    Width of the shadow at the box's rows ~ f b (1/z_near - 1/z_far) px."""
    z = np.full((40, 200), 4.0)
    z[10:30, 100:140] = 1.0
    f, b = 500.0, 0.075
    sh = projector_shadow(z, f, b)
    expected = f * b * (1 / 1.0 - 1 / 4.0)  # 28 px
    row = sh[20]
    cols = np.nonzero(row)[0]
    assert len(cols) == pytest.approx(expected, abs=2)
    assert cols.min() == 140  # on the far wall, starting at the box's right edge
    assert np.all(z[20, cols] == 4.0) and not sh[:10].any() and not sh[30:].any()


def test_effects_off_leave_the_old_presets_bytes() -> None:
    """The structured-light effects draw nothing when off: the eval preset's sensor gives the same
    values with or without the albedo / specular / fx inputs."""
    rng_img = np.random.default_rng(0)
    z = rng_img.uniform(0.5, 6.0, (50, 70))
    cos = rng_img.uniform(0.1, 1.0, (50, 70))
    p = get_preset("eval").depth_noise
    a = dense_depth_noise(z, cos, np.random.default_rng(9), p)
    b = dense_depth_noise(z, cos, np.random.default_rng(9), p, albedo=np.zeros_like(z), specular=np.ones_like(z, bool),
                          fx=400.0)
    np.testing.assert_array_equal(a, b)
    assert DepthNoise().shadow_baseline_m == 0.0 and p.specular_dropout == 0.0


def test_scene_statistics_are_reported(indoor: tuple[Path, dict]) -> None:
    _, summary = indoor
    per = summary["objects_per_scene"]
    assert per["annotated_mean"] >= 2.0
    d = summary["object_depth_m"]
    assert 1.0 < d["median"] < 6.0 and d["max"] <= 9.0
    assert 0.0 < summary["share_occluded"] < 1.0 and 0.0 < summary["share_truncated"] < 1.0
    assert 0.75 < summary["depth_valid_share"]["mean"] < 0.99
