"""Session fixtures: the demo's synthetic scene sets and their fully processed workspaces.

Built once per test session: `--preset eval` scenes with dense sensor depth and with LiDAR-like
sparse depth, and three workspaces — with masks, box-only (masks withheld), sparse depth.
"""

from __future__ import annotations

import pytest

from datagen.demo import DEMO_OVERRIDES, build_workspace
from datagen.synth import generate_scenes

SCENES, SEED = 12, 7


@pytest.fixture(scope="session")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    generate_scenes(root / "dense", SCENES, SEED, preset="eval")
    generate_scenes(root / "sparse", SCENES, SEED, sparse_depth=True, preset="eval")
    return root


@pytest.fixture(scope="session")
def workspaces(scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("ws")
    out = {}
    for name, sub, no_masks in (("masks", "dense", False), ("box_only", "dense", True), ("sparse", "sparse", False)):
        ws, report = build_workspace(root / name, scenes / sub, no_masks=no_masks, overrides=DEMO_OVERRIDES,
                                     workers=2)
        assert report.ok, [f for s in report.stages for f in s.failures]
        out[name] = ws
    return out


@pytest.fixture(scope="session")
def vlm_workspace(tmp_path_factory):
    """A smaller processed workspace (6 `--preset eval` scenes, masks) for the VLM stages' tests, which
    copy it and paint or craft on the copy."""
    root = tmp_path_factory.mktemp("vlm_ws")
    generate_scenes(root / "scenes", 6, SEED, preset="eval")
    ws, report = build_workspace(root / "ws", root / "scenes", overrides=DEMO_OVERRIDES, workers=2)
    assert report.ok, [f for s in report.stages for f in s.failures]
    return ws
