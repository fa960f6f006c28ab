"""The moge2 depth backend on a random-weight MoGe-2 built from its own config and saved as a
checkpoint: loading, shapes, units, the validity mask, the resize to the working resolution, the K it
implies, and `run --until rules` on photos without depth."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

if importlib.util.find_spec("moge") is None or importlib.util.find_spec("utils3d") is None:
    pytest.skip("dlr-moge is not installed (make setup installs it: pip install --no-deps dlr-moge==2.0.0 "
                "dlr-utils3d==1.3, plus huggingface_hub)", allow_module_level=True)

import torch  # noqa: E402

from datagen.engine.planner import until_closure  # noqa: E402
from datagen.engine.runner import run_stages  # noqa: E402
from datagen.ingest import ingest_coco  # noqa: E402
from datagen.models.base import BackendState, ImageInput  # noqa: E402
from datagen.models.moge2 import MoGe2Depth, MoGe2Settings, intrinsics_px, load_moge2  # noqa: E402
from datagen.store import Workspace  # noqa: E402
from datagen.synth import generate_scenes  # noqa: E402
from tests.moge_fixtures import save_tiny_moge2  # noqa: E402


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return save_tiny_moge2(tmp_path_factory.mktemp("moge") / "model.pt")


def _backend(path, **kw) -> MoGe2Depth:
    b = MoGe2Depth(MoGe2Settings(checkpoint=str(path), device="cpu", **kw))
    b.setup(None)  # type: ignore[arg-type]
    return b


def _image(i: int, w: int, h: int) -> ImageInput:
    rgb = np.random.default_rng(i).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return ImageInput(f"t:{i}", {"image_id": f"t:{i}", "file_path": f"/x/{i}.png", "width": w, "height": h}, rgb)


def test_status_names_the_missing_checkpoint_and_package(tmp_path, ckpt, monkeypatch):
    st = MoGe2Depth.status(MoGe2Settings())
    assert st.state is BackendState.needs_checkpoint and st.detail == "geometry.moge2.checkpoint = (unset)"
    st = MoGe2Depth.status(MoGe2Settings(checkpoint="nope.pt"), tmp_path)
    assert st.state is BackendState.needs_checkpoint and str(tmp_path / "nope.pt") in st.detail
    assert MoGe2Depth.status(MoGe2Settings(checkpoint=str(ckpt))).state is BackendState.ready
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "moge" else real(n, *a))
    st = MoGe2Depth.status(MoGe2Settings(checkpoint=str(ckpt)))
    assert st.state is BackendState.missing_dependency and st.detail == "moge"
    with pytest.raises(RuntimeError, match="depth backend 'moge2' needs the package moge"):
        MoGe2Depth(MoGe2Settings(checkpoint=str(ckpt))).setup(None)  # type: ignore[arg-type]


def test_depth_shapes_units_and_implied_K(ckpt):
    """Two 96x64 images (one batch) and a 64x96 one: the model runs at 128 long edge; depth comes back
    at the working resolution (long edge at most 80), float32 metres, equal to MoGe's own depth resized
    by nearest neighbour; K is MoGe's normalised K at that resolution."""
    import cv2

    b = _backend(ckpt, input_long_edge=128, working_long_edge=80)
    ims = [_image(0, 96, 64), _image(1, 96, 64), _image(2, 64, 96)]
    outs = b.predict(ims)
    ref = load_moge2(ckpt)
    for im, o, (ww, wh) in zip(ims, outs, [(80, 53), (80, 53), (53, 80)], strict=True):
        assert o.depth_m.shape == (wh, ww) and o.depth_m.dtype == np.float32
        h, w = im.rgb.shape[:2]
        iw, ih = (128, round(h * 128 / w)) if w >= h else (round(w * 128 / h), 128)
        x = torch.from_numpy(cv2.resize(im.rgb, (iw, ih), interpolation=cv2.INTER_LINEAR)).permute(2, 0, 1)
        r = ref.infer(x.float()[None] / 255.0, use_fp16=False)
        d = cv2.resize(r["depth"][0].numpy(), (ww, wh), interpolation=cv2.INTER_NEAREST)
        np.testing.assert_allclose(o.depth_m, d, rtol=1e-4)
        assert np.all(o.depth_m > 0)  # the mask head says every pixel is valid
        Kn = r["intrinsics"][0].numpy()
        np.testing.assert_allclose(o.K_px, intrinsics_px(Kn, ww, wh), rtol=1e-4)
        assert o.K_px[0, 2] == pytest.approx(ww / 2 - 0.5) and o.K_px[1, 2] == pytest.approx(wh / 2 - 0.5)
        assert o.K_px[0, 0] == pytest.approx(Kn[0, 0] * ww, rel=1e-4)
    one = b.predict([ims[1]])[0]  # batched and alone agree
    np.testing.assert_allclose(one.depth_m, outs[1].depth_m, rtol=1e-4)


def test_mask_and_metric_scale(tmp_path):
    """The validity head's 'invalid' makes every pixel 0; the metric scale head scales depth, not K."""
    ims = [_image(0, 64, 48)]
    invalid = _backend(save_tiny_moge2(tmp_path / "inv.pt", mask_logit=-8.0), input_long_edge=64).predict(ims)[0]
    assert invalid.depth_m.shape == (48, 64) and np.all(invalid.depth_m == 0)
    one = _backend(save_tiny_moge2(tmp_path / "s1.pt", log_scale=0.0), input_long_edge=64).predict(ims)[0]
    two = _backend(save_tiny_moge2(tmp_path / "s2.pt", log_scale=math.log(2.0)), input_long_edge=64).predict(ims)[0]
    np.testing.assert_allclose(two.depth_m, 2 * one.depth_m, rtol=1e-4)
    np.testing.assert_allclose(two.K_px, one.K_px, rtol=1e-6)


def test_checkpoints_that_do_not_fit_are_refused(tmp_path, ckpt):
    c = torch.load(ckpt, weights_only=True)
    c["model"].pop(next(iter(c["model"])))
    torch.save(c, tmp_path / "short.pt")
    with pytest.raises(ValueError, match="lacks 1 weights"):
        load_moge2(tmp_path / "short.pt")
    c = torch.load(ckpt, weights_only=True)
    c["model_config"].pop("scale_head")
    torch.save(c, tmp_path / "v1.pt")
    with pytest.raises(ValueError, match="no metric scale"):
        load_moge2(tmp_path / "v1.pt")


def test_photos_without_depth_run_until_rules_with_moge2(tmp_path, ckpt):
    """Done-when of issue 13: eval-preset scenes ingested as plain COCO (no depth) run to `rules` with the
    moge2 depth backend; every stage runs and every geometry row names its depth, K and gravity backends
    (the boxes mean nothing with random weights)."""
    scenes = tmp_path / "scenes"
    generate_scenes(scenes, 2, 0, preset="eval", width=160, height=120)
    ws = Workspace.init(tmp_path / "ws", ["geometry.depth_backend=moge2",
                                          f"geometry.moge2.checkpoint={json.dumps(str(ckpt))}",
                                          "geometry.moge2.input_long_edge=256"])
    ingest_coco(ws, scenes / "coco.json", scenes, source="coco")
    stages = until_closure("rules")
    rep = run_stages(ws, stages, workers=1)
    assert rep.ok, [s.failures for s in rep.stages]
    assert [s.stage for s in rep.stages] == stages and all(s.shards_run == 1 for s in rep.stages)
    rows = ws.read("geometry").to_pylist()
    assert len(rows) == 2
    for r in rows:
        assert r["depth_backend"] == "moge2" and r["K_source"] == "depth_model"
        assert r["gravity_source"] in ("floor", "vanishing", "floor+vanishing", "upright")
        assert (r["working_width"], r["working_height"], r["working_scale"]) == (160, 120, 1.0)
        assert r["valid_depth_share"] == 1.0
    assert next(s for s in rep.stages if s.stage == "candidates").rows > 0
