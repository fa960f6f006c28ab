"""Pieces of the VLM stages that need no workspace: prompt files, which endpoint a stage calls, the
scorer choice of ``[vlm_score] scorer = "auto"``, and the composite seam pre-check on synth collages."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    for var in [v for v in __import__("os").environ if v.startswith("DATAGEN_")]:
        monkeypatch.delenv(var)


def test_prompts_are_versioned_package_files():
    from datagen.prompts import available, load

    text, version = load("vlm_score")
    assert version == "v1" and "{category}" in text and "tilt" in text
    assert load("vlm_score.v1") == (text, version)
    assert {"depicted", "composite", "vlm_score"} <= set(available())
    with pytest.raises(KeyError, match="no prompt file 'vlm_score.v9'"):
        load("vlm_score.v9")


def test_a_vlm_is_configured_only_when_a_base_url_is_set(tmp_path, monkeypatch):
    from datagen.config import load_config
    from datagen.plugins import load_plugins
    from datagen.vlm.config import endpoint

    load_plugins()
    cfg = load_config(tmp_path)
    assert cfg["vlm"].base_url == "" and endpoint(cfg, "depicted") is None and endpoint(cfg, "vlm_score") is None
    assert cfg["llm"].base_url == "http://127.0.0.1:8000/v1"  # [llm] (priors) keeps its default
    cfg = load_config(tmp_path, ["vlm.base_url='http://h:1/v1'", "vlm_score.model='molmo2-ft'"])
    assert endpoint(cfg, "depicted").model == "Qwen3.5-9B"
    ep = endpoint(cfg, "vlm_score")
    assert ep.model == "molmo2-ft" and ep.base_url == "http://h:1/v1"
    cfg = load_config(tmp_path, ["composite.base_url='http://other:2/v1'"])  # a stage's own endpoint
    assert endpoint(cfg, "composite").base_url == "http://other:2/v1" and endpoint(cfg, "depicted") is None
    monkeypatch.setenv("DATAGEN_VLM_BASE_URL", "http://env:3/v1")
    monkeypatch.setenv("DATAGEN_VLM_MODEL", "env-model")
    ep = endpoint(load_config(tmp_path), "depicted")
    assert ep.base_url == "http://env:3/v1" and ep.model == "env-model"


def test_scorer_auto_prefers_the_vlm_then_an_implemented_geometric_backend(tmp_path):
    from datagen.config import load_config
    from datagen.models import registry
    from datagen.models.base import Scorer
    from datagen.plugins import load_plugins
    from datagen.vlm.scoring import resolve_scorer

    load_plugins()
    registry.backends("scorer")  # load the entry points first
    existing = registry._REGISTERED.get(("scorer", "geometric"))
    name, why = resolve_scorer(load_config(tmp_path))
    if existing is None or existing.status().state != "ready":
        assert name is None and why.startswith("skipped: no VLM configured") and "scorer.geometric" in why

    class Geometric(Scorer):
        name = "geometric"
        description = "test stand-in"

    registry._REGISTERED[("scorer", "geometric")] = Geometric
    try:
        assert resolve_scorer(load_config(tmp_path))[0] == "geometric"
        assert resolve_scorer(load_config(tmp_path, ["vlm.base_url='http://h:1/v1'"]))[0] == "vlm"
        Geometric.implemented = False
        assert resolve_scorer(load_config(tmp_path))[0] is None
        with pytest.raises(NotImplementedError, match="not implemented: .*scorer.geometric"):
            resolve_scorer(load_config(tmp_path, ["vlm_score.scorer='geometric'"]))
    finally:
        if existing is None:
            registry._REGISTERED.pop(("scorer", "geometric"))
        else:
            registry._REGISTERED[("scorer", "geometric")] = existing


def test_seam_precheck_finds_collages_of_synth_images_not_single_ones(vlm_workspace):
    """Gutter pairs and 2x2 grids (the layouts the pre-check answers at the default 0.9 in
    bench_composite_seams.py) are answered "composite" at the seam; single renders are always asked."""
    from datagen.vlm.config import CompositeConfig
    from datagen.vlm.crops import whole_image
    from datagen.vlm.seams import precheck

    cfg = CompositeConfig()
    paths = sorted((vlm_workspace.root.parent / "scenes" / "images").glob("*.png"))[:6]
    imgs = [np.asarray(Image.open(p).convert("RGB")) for p in paths]

    def half(img, w, h):
        return np.asarray(Image.fromarray(img).resize((w, h)))

    for a, b in zip(imgs, imgs[1:], strict=False):
        h, w = a.shape[:2]
        pair = np.concatenate([half(a, w // 2 - 3, h), np.full((h, 6, 3), 255, np.uint8),
                               half(b, w - w // 2 - 3, h)], axis=1)
        verdict, seam = precheck(whole_image(pair, cfg.max_side), cfg.seam_composite_min, cfg.seam_single_max)
        assert verdict is True and seam.axis == "vertical" and abs(seam.position - w // 2) <= 4
    for a in imgs:
        verdict, seam = precheck(whole_image(a, cfg.max_side), cfg.seam_composite_min, cfg.seam_single_max)
        assert verdict is None and seam.strength < 0.6  # asked, never answered "composite"
    # Answering clear singles too (seam_single_max) is a choice: with it, a weak-seam image is "single".
    weakest = min(precheck(a, 1.0, 0.99)[1].strength for a in imgs)
    assert precheck(imgs[0], cfg.seam_composite_min, 0.99)[0] is False and weakest < 0.6
