"""Geometry backends: the ordered lists, vanishing-point gravity, floor+vanishing, skipped backends,
the import round trip, eval geometry, and the migration of the first config and row values."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen.config import ConfigError
from datagen.engine.runner import run_stages
from datagen.evaluation.geometry import evaluate_geometry
from datagen.export.omni3d import export_split
from datagen.geometry.gravity import gravity_from_roll_pitch
from datagen.geometry.vanishing import vertical_vanishing_gravity
from datagen.ingest import ingest_coco, ingest_omni3d
from datagen.lifting.geometry import GeometryConfig, combine_gravity
from datagen.models.base import GravityOutput
from datagen.models.registry import list_backends
from datagen.store import Workspace
from datagen.synth import generate_scenes
from schemas import GeometryRow

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """Scenes with roll and pitch up to 20 degrees."""
    root = tmp_path_factory.mktemp("tilted")
    generate_scenes(root, 4, 3, width=320, height=240, camera_tilt_deg=20)
    return root


def _angle(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _segments_of(lines_3d: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray) -> np.ndarray:
    out = []
    for a, b in lines_3d:
        pa, pb = K @ a, K @ b
        out.append([*(pa[:2] / pa[2]), *(pb[:2] / pb[2])])
    return np.asarray(out)


def test_vanishing_recovers_gravity_from_fabricated_segments():
    """Vertical 3D lines (along a known gravity) plus horizontal clutter, projected with K: the
    vertical direction comes back within a tenth of a degree, pointing down the image."""
    rng = np.random.default_rng(0)
    g = gravity_from_roll_pitch(np.deg2rad(12.0), np.deg2rad(-15.0))  # camera rolled and looking up
    h1 = np.cross(g, [0, 0, 1.0])
    h1 /= np.linalg.norm(h1)
    h2 = np.cross(g, h1)
    lines = []
    for _ in range(15):  # vertical edges in front of the camera
        p = np.array([rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(3, 6)])
        lines.append((p, p + g * rng.uniform(0.5, 1.5)))
    for _ in range(30):  # horizontal edges (two directions)
        p = np.array([rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(3, 6)])
        lines.append((p, p + (h1 if rng.random() < 0.5 else h2) * rng.uniform(0.5, 1.5)))
    res = vertical_vanishing_gravity(_segments_of(lines, K), K, rng=0)
    assert res is not None and res.gravity_cam[1] > 0
    assert _angle(res.gravity_cam, g) < 0.1
    assert res.inliers == 15 and 0.2 < res.confidence <= 1.0
    # too few vertical segments: no answer
    assert vertical_vanishing_gravity(_segments_of(lines[:3], K), K, rng=0) is None


def test_combine_floor_and_vanishing():
    g = np.array([0.0, 1.0, 0.0])
    g3 = gravity_from_roll_pitch(np.deg2rad(3.0), 0.0)
    g20 = gravity_from_roll_pitch(np.deg2rad(20.0), 0.0)
    f, v = GravityOutput(g, 0.5), GravityOutput(g3, 0.5)
    got, src, _ = combine_gravity(f, v, 0.2, 5.0)
    assert src == "floor+vanishing" and abs(_angle(got, g) - 1.5) < 1e-6  # equal weights: the bisector
    got, src, conf = combine_gravity(GravityOutput(g20, 0.9), GravityOutput(g, 0.6), 0.2, 5.0)
    assert src == "floor" and conf == 0.9 and _angle(got, g20) < 1e-9  # disagree: the more confident
    got, src, _ = combine_gravity(GravityOutput(g20, 0.1), GravityOutput(g, 0.6), 0.2, 5.0)
    assert src == "vanishing"  # the floor's answer is below the confidence floor
    assert combine_gravity(GravityOutput(None, 0.0), GravityOutput(None, 0.0), 0.2, 5.0) is None


def _run(ws_root: Path, scenes: Path, sets: list[str], coco: bool = False):
    ws = Workspace.init(ws_root, sets)
    if coco:
        ingest_coco(ws, scenes / "coco.json", scenes, source="synth")
    else:
        ingest_omni3d(ws, scenes / "omni3d.json", scenes, depth_dir=scenes / "depth")
    rep = run_stages(ws, ["geometry"], workers=1)
    assert rep.ok, rep.stages[0].failures
    return ws, rep


def test_vanishing_and_combination_on_tilted_scenes(tmp_path, tilted):
    """Vanishing alone and the default list without the dataset's gravity stay within 2 degrees of the
    GT on tilted synthetic scenes, as `eval geometry` measures it."""
    for name, lst in (("vanishing", ["vanishing"]), ("default", ["floor", "vanishing", "upright"])):
        ws, _ = _run(tmp_path / name, tilted, [f"geometry.gravity_backends={json.dumps(lst)}"])
        rep = evaluate_geometry(ws, tilted / "omni3d.json", gt_depth=tilted / "depth")
        assert rep["matched"] == 4 and not rep["unmatched"]
        errs = sorted(r["gravity_error_deg"] for r in rep["images"])
        print(name, errs)
        assert rep["gravity"]["all"]["n"] == 4 and rep["gravity"]["all"]["median"] < 2.0, rep["gravity"]
        assert errs[2] < 3.0 and errs[3] < 10.0, errs  # small images: one hard view (a lone shelf) may miss
        assert rep["intrinsics"]["dataset"]["max"] < 1e-6
        assert rep["depth"]["sensor"]["abs_rel"]["max"] < 1e-6 and rep["depth"]["sensor"]["delta1"]["mean"] == 1.0
        sources = {r["gravity_source"] for r in ws.read("geometry").to_pylist()}
        assert sources <= ({"vanishing"} if name == "vanishing" else {"floor", "vanishing", "floor+vanishing"})


def _slope_the_floor(root: Path, slope_deg: float = 12.0, rise_m: float = 0.4, top: float = 0.35) -> None:
    """Cover the lower view of every scene with a large surface sloped ``slope_deg`` off level (a
    duvet, a ramp): ``rise_m`` above the floor at the camera's foot, descending away from the camera,
    so that it is the lowest large surface in view. The RGB is left as rendered."""
    from PIL import Image

    from datagen.geometry.gravity import gravity_aligned_frame

    a = np.deg2rad(slope_deg)
    for im in json.loads((root / "omni3d.json").read_text())["images"]:
        p = root / "depth" / Path(im["file_path"]).with_suffix(".png").name
        d = np.asarray(Image.open(p), dtype=np.float64) / 1000.0
        g, Ki = np.asarray(im["gravity_cam"]), np.linalg.inv(np.asarray(im["K"]))
        h, w = d.shape
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        rays = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64) @ Ki.T
        cam_h = np.quantile(((rays * d[..., None]) @ g)[d > 0], 0.98)  # the floor is the lowest surface
        n = gravity_aligned_frame(g).T @ np.array([0.0, np.cos(a), -np.sin(a)])
        t = (cam_h - rise_m) * np.cos(a) / np.maximum(rays @ n, 1e-9)
        cover = (v > top * h) & (rays @ n > 1e-9) & (t < d)
        Image.fromarray(np.round(np.where(cover, t, d) * 1000).astype(np.uint16)).save(p)


def test_a_sloped_surface_filling_the_view_does_not_fool_the_default_list(tmp_path):
    """A large surface sloped 12 degrees off level covers the lower view (the depth is changed, the
    RGB is not): the default list, floor and vanishing together, stays within 2 degrees."""
    root = tmp_path / "scenes"
    generate_scenes(root, 3, 5, width=320, height=240)  # cameras 5-30 degrees down, as indoor photos
    _slope_the_floor(root)
    errs = {}
    for name, lst in (("floor", ["floor", "upright"]), ("default", ["floor", "vanishing", "upright"])):
        ws, _ = _run(tmp_path / name, root, [f"geometry.gravity_backends={json.dumps(lst)}"])
        rep = evaluate_geometry(ws, root / "omni3d.json")
        errs[name] = [(r["gravity_source"], round(r["gravity_error_deg"], 2)) for r in rep["images"]]
    print(errs)  # the floor alone: 0.03, 4.96 and 0.58 degrees when written
    assert all(e < 2.0 for _, e in errs["default"]), errs
    assert max(e for _, e in errs["default"]) < max(e for _, e in errs["floor"])


def test_skipped_backend_warns_once_and_is_recorded(tmp_path, tilted):
    ws, rep = _run(tmp_path / "ws", tilted, ['geometry.gravity_backends=["perspectivefields", "vanishing", "upright"]',
                                             'geometry.intrinsics_backends=["wildcamera", "dataset"]'])
    warnings = rep.stages[0].warnings
    assert len(warnings) == 2 and all("skipped: missing_dependency" in w for w in warnings), warnings
    assert any("perspectivefields" in w for w in warnings) and any("wildcamera" in w for w in warnings)
    msgs = ws.query("SELECT message FROM stage_runs WHERE stage = 'geometry'").to_pylist()
    assert msgs and all("perspectivefields" in m["message"] for m in msgs)
    rows = ws.read("geometry").to_pylist()
    assert {r["K_source"] for r in rows} == {"dataset"} and {r["gravity_source"] for r in rows} == {"vanishing"}


def test_unknown_backend_names_and_a_depth_backend_that_is_not_ready(tmp_path, tilted):
    with pytest.raises(ConfigError, match="unknown gravity backend 'vanishin'"):
        Workspace.init(tmp_path / "a", ['geometry.gravity_backends=["vanishin"]'])
    with pytest.raises(ConfigError, match="names a backend twice"):
        Workspace.init(tmp_path / "b", ['geometry.intrinsics_backends=["dataset", "dataset"]'])
    ws = Workspace.init(tmp_path / "c", ["geometry.depth_backend=import"])
    ingest_omni3d(ws, tilted / "omni3d.json", tilted)
    rep = run_stages(ws, ["geometry"], workers=1)
    assert not rep.ok and "needs a checkpoint: geometry.import.root = (unset)" in rep.stages[0].failures[0]


def test_first_config_flags_and_row_values_migrate():
    c = GeometryConfig.model_validate({"use_dataset_intrinsics": False, "use_dataset_gravity": False,
                                       "estimate_gravity": False})
    assert c.intrinsics_backends == ["exif", "depth_model", "fallback"]
    assert c.gravity_backends == ["vanishing", "upright"]
    c = GeometryConfig.model_validate({"use_dataset_gravity": True, "estimate_gravity": True})
    assert c.gravity_backends == ["dataset", "floor", "vanishing", "upright"]
    row = dict(image_id="a", shard=0, depth_artifact="x.npy", depth_backend="sensor", working_width=2,
               working_height=2, working_scale=1.0, K_px=K.tolist(), gravity_cam=[0, 1, 0], valid_depth_share=1.0)
    r = GeometryRow(**row, K_source="default", gravity_source="estimated")
    assert (r.K_source, r.gravity_source) == ("fallback", "floor")
    with pytest.raises(ValueError, match="not a backend name"):
        GeometryRow(**row, K_source="Not A Name", gravity_source="floor")


def test_backends_list_shows_geometry_backends(tmp_path):
    states = {(r["kind"], r["name"]): r["state"] for r in list_backends()}
    for key in [("intrinsics", n) for n in ("dataset", "exif", "depth_model", "fallback")] + \
               [("gravity", n) for n in ("dataset", "floor", "vanishing", "upright", "depth_model")]:
        assert states[key] == "ready", key
    assert states[("depth", "import")] == "needs_checkpoint"
    assert states[("intrinsics", "wildcamera")] == "missing_dependency"
    assert states[("gravity", "perspectivefields")] == "missing_dependency"


def test_import_round_trip_of_our_own_export(tmp_path, tilted):
    """Export -> the same photos ingested as plain COCO -> `import` (wilddet3d layout) gives the same
    geometry rows: depth within 1 mm, K and gravity equal."""
    ws1, _ = _run(tmp_path / "ws1", tilted, [])
    export_split(ws1, "all", tmp_path / "export")
    sets = ["geometry.depth_backend=import", f"geometry.import.root={json.dumps(str(tmp_path / 'export'))}",
            'geometry.gravity_backends=["dataset", "depth_model", "floor", "vanishing", "upright"]']
    ws2, _ = _run(tmp_path / "ws2", tilted, sets, coco=True)

    def by_file(ws):
        files = {r["image_id"]: Path(r["file_path"]).name for r in ws.read("images").to_pylist()}
        return {files[r["image_id"]]: r for r in ws.read("geometry").to_pylist()}

    a, b = by_file(ws1), by_file(ws2)
    assert set(a) == set(b) and len(a) == 4
    for k, ra in a.items():
        rb = b[k]
        assert (rb["depth_backend"], rb["K_source"], rb["gravity_source"]) == ("import", "depth_model", "depth_model")
        for key in ("working_width", "working_height", "working_scale", "valid_depth_share"):
            assert ra[key] == rb[key], key
        np.testing.assert_allclose(rb["K_px"], ra["K_px"], atol=1e-9)
        np.testing.assert_allclose(rb["gravity_cam"], ra["gravity_cam"], atol=1e-9)
        da, db = np.load(ws1.abspath(ra["depth_artifact"])), np.load(ws2.abspath(rb["depth_artifact"]))
        assert np.abs(da - db).max() <= 0.001
        assert (ra["floor_normal"] is None) == (rb["floor_normal"] is None)  # a camera tilted up sees no floor
        if ra["floor_normal"] is not None:
            np.testing.assert_allclose(rb["floor_normal"], ra["floor_normal"], atol=0.02)


def test_import_folder_layout(tmp_path, tilted):
    """Per-image .npy depth (metres) at half resolution plus cameras.csv with K and gravity."""
    o3 = json.loads((tilted / "omni3d.json").read_text())
    folder = tmp_path / "geo"
    folder.mkdir()
    lines = ["image,fx,fy,cx,cy,gx,gy,gz"]
    for im in o3["images"][:2]:
        Kg, g = np.asarray(im["K"]), im["gravity_cam"]
        lines.append(f"{im['file_path']},{Kg[0, 0]},{Kg[1, 1]},{Kg[0, 2]},{Kg[1, 2]},{g[0]},{g[1]},{g[2]}")
        np.save(folder / (Path(im["file_path"]).stem + ".npy"), np.full((120, 160), 2.5, np.float32))
    (folder / "cameras.csv").write_text("\n".join(lines) + "\n")
    sets = ["geometry.depth_backend=import", f"geometry.import.root={json.dumps(str(folder))}",
            "geometry.import.layout=folder", 'geometry.gravity_backends=["depth_model", "upright"]']
    ws = Workspace.init(tmp_path / "ws", sets)
    ingest_coco(ws, tilted / "coco.json", tilted, source="synth")
    rep = run_stages(ws, ["geometry"], workers=1)
    rows = {r["image_id"]: r for r in ws.read("geometry").to_pylist()}
    assert len(rows) == 2 and rep.stages[0].errors == 2
    errs = ws.query("SELECT kind, message FROM errors WHERE stage = 'geometry'").to_pylist()
    assert {e["kind"] for e in errs} == {"not_imported"} and "000003.png" in " ".join(e["message"] for e in errs)
    for im in o3["images"][:2]:
        r = rows[f"synth:{im['id']}"]
        assert (r["working_width"], r["working_height"], r["working_scale"]) == (160, 120, 0.5)
        assert r["K_source"] == "depth_model" and r["gravity_source"] == "depth_model"
        np.testing.assert_allclose(r["K_px"][0][0], im["K"][0][0] / 2)
        np.testing.assert_allclose(r["gravity_cam"], im["gravity_cam"], atol=1e-5)  # the JSON rounds to 1e-6
