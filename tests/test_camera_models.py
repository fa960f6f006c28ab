"""WildCamera and PerspectiveFields adapters: their pre- and post-processing on fabricated model outputs
(the authors' code is not on the package index, so their networks do not run here)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from datagen.geometry.camera import scale_intrinsics
from datagen.geometry.gravity import gravity_from_roll_pitch, roll_pitch_from_gravity
from datagen.models.base import BackendState, ImageInput
from datagen.models.perspectivefields import (
    PerspectiveFieldsGravity,
    PerspectiveFieldsSettings,
    gravity_from_perspectivefields,
    perspectivefields_input,
)
from datagen.models.wildcamera import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    WildCameraIntrinsics,
    WildCameraSettings,
    intrinsics_from_incidence,
    wildcamera_input,
)


def _incidence(K_theirs: np.ndarray, w: int = 640, h: int = 480) -> np.ndarray:
    """The incidence field a perfect WildCamera predicts for K (pixel centres at i + 0.5)."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], 0).reshape(3, -1)
    rays = np.linalg.inv(K_theirs) @ rays
    return (rays / np.linalg.norm(rays, axis=0)).reshape(3, h, w)


def _image(i, w, h):
    rgb = np.random.default_rng(i).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return ImageInput(f"t:{i}", {"width": w, "height": h, "file_path": f"{i}.jpg"}, rgb)


def test_wildcamera_input_is_resized_and_imagenet_normalised():
    x = wildcamera_input(np.full((300, 500, 3), 128, np.uint8))
    assert x.shape == (3, 480, 640) and x.dtype == np.float32
    np.testing.assert_allclose(x[:, 0, 0], (128 / 255 - IMAGENET_MEAN) / IMAGENET_STD, rtol=1e-6)


def test_intrinsics_from_a_fabricated_incidence_field():
    K_theirs = np.array([[520.0, 0, 330.0], [0, 505.0, 236.0], [0, 0, 1]])
    inc = _incidence(K_theirs)
    rng = np.random.default_rng(0)
    inc = inc + rng.normal(0, 1e-4, inc.shape)
    bad = rng.random(inc.shape[1:]) < 0.1  # a tenth of the pixels predict nonsense
    inc[:, bad] = rng.normal(0, 1, (3, int(bad.sum())))
    K, share = intrinsics_from_incidence(inc)
    ours = K_theirs.copy()
    ours[:2, 2] -= 0.5  # our pixel centres are at integers
    np.testing.assert_allclose(K, ours, atol=0.2)
    assert 0.85 < share < 0.92


def test_wildcamera_estimate_rescales_to_the_original_image():
    b = WildCameraIntrinsics(WildCameraSettings())
    K640 = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
    b.incidence = lambda batch: np.stack([_incidence(K640)] * len(batch))  # the network's output
    (out,) = b.estimate([_image(0, 1280, 960)])
    ours = K640.copy()
    ours[:2, 2] -= 0.5
    np.testing.assert_allclose(out.K_px, scale_intrinsics(ours, 2.0, 2.0), atol=0.1)
    assert out.K_px[0, 0] == pytest.approx(1200.0, abs=0.1) and out.confidence > 0.99


def test_perspectivefields_angles_to_our_gravity():
    for r, p in [(0.0, 0.0), (10.0, 0.0), (0.0, 20.0), (-7.0, -12.0)]:
        rr, pp = np.deg2rad(r), np.deg2rad(p)
        theirs = np.array([np.cos(pp) * np.sin(rr), np.cos(pp) * np.cos(rr), -np.sin(pp)])  # their ray height
        np.testing.assert_allclose(gravity_from_perspectivefields(r, p), theirs, atol=1e-12)
    g = gravity_from_perspectivefields(0.0, 20.0)  # their pitch > 0: looking up, so gravity leans back
    assert g[2] < 0 and np.degrees(roll_pitch_from_gravity(g)[1]) == pytest.approx(-20.0)
    np.testing.assert_allclose(gravity_from_perspectivefields(10.0, 0.0), gravity_from_roll_pitch(np.deg2rad(-10), 0))


def test_perspectivefields_estimate_on_a_fabricated_batch():
    seen = {}

    class FakeParamNet:
        cfg = SimpleNamespace(DATALOADER=SimpleNamespace(RESIZE=(240, 320)), INPUT=SimpleNamespace(FORMAT="BGR"))

        def forward(self, inputs):
            seen["inputs"] = inputs
            import torch

            # as the authors' model: per-image fields, the batch's camera parameters in the first result
            return [{"pred_roll": torch.tensor([5.0, -3.0]), "pred_pitch": torch.tensor([-10.0, 4.0])}, {}]

    b = PerspectiveFieldsGravity(PerspectiveFieldsSettings(confidence=0.7))
    b.model = FakeParamNet()
    ims = [_image(0, 640, 480), _image(1, 500, 400)]
    outs = b.estimate(ims, [None, None], [None, None], [None, None])
    x = seen["inputs"][0]
    assert tuple(x["image"].shape) == (3, 240, 320) and (x["height"], x["width"]) == (480, 640)
    ref = perspectivefields_input(ims[0].rgb[:, :, ::-1].copy(), (240, 320), "RGB")["image"]
    np.testing.assert_allclose(x["image"].numpy(), ref.numpy())  # BGR model: channels swapped
    np.testing.assert_allclose(outs[0].gravity_cam, gravity_from_perspectivefields(5.0, -10.0))
    np.testing.assert_allclose(outs[1].gravity_cam, gravity_from_perspectivefields(-3.0, 4.0))
    assert outs[0].confidence == 0.7 and outs[1].diagnostics["pitch_deg"] == 4.0


def test_without_the_authors_code_both_say_missing_dependency(tmp_path):
    ck = tmp_path / "w.pth"
    ck.write_bytes(b"x")
    st = WildCameraIntrinsics.status(WildCameraSettings(checkpoint=str(ck)))
    assert st.state is BackendState.missing_dependency and st.detail == "WildCamera"
    st = PerspectiveFieldsGravity.status(PerspectiveFieldsSettings(checkpoint=str(ck)))
    assert st.state is BackendState.missing_dependency and st.detail == "perspective2d"
