"""Stage `candidates`: object points and each configured generator's raw box, per object
(:mod:`datagen.lifting.candidates`). Generators are backends (``datagen backends list``): the CPU
ones are ``ransac_pca`` (the paper's geometric fitter), ``prior_fit`` (ours) and the
evaluation-only ``tight_pca_baseline``; each has its settings in ``[candidates.<name>]``.
"""

from __future__ import annotations

from typing import Any

from datagen.config import Config, register_section
from datagen.engine.contract import GroupOutput, Resources, ShardStage, register_stage
from datagen.lifting.candidates import candidates_config_model, generators_resources, lift_image, make_generators
from datagen.models.base import CandidateGenerator
from schemas import ObjectPointsRow, RawCandidateRow

register_section("candidates", candidates_config_model())


@register_stage
class CandidatesStage(ShardStage):
    name = "candidates"
    version = 8  # 2: round footprints, boundary compensation, per-side leak; 3: thin-side bound probe; 4: holes;
    # 5: other annotations' boxes claim their cells; 6: box-only second segmentation when the choice leaks;
    # 7: yaw hypotheses scored on a strided subset; 8: sparse (LiDAR) maps: every return, 3D segments
    inputs = ("images", "geometry", "objects")
    outputs = (RawCandidateRow, ObjectPointsRow)
    config_section = "candidates"

    generators: dict[str, CandidateGenerator]

    @classmethod
    def resources_for(cls, config: Config) -> Resources:
        return generators_resources(config)

    def setup(self, config: Config) -> None:
        self.generators = make_generators(self.ws, config)

    def backends_in_use(self) -> list[Any]:
        return list(self.generators.values())

    def groups(self, inputs, config):
        """One group per image with a geometry row (the geometry stage recorded why others have none)."""
        images = {r["image_id"]: r for r in inputs["images"].to_pylist()}
        geometry = {r["image_id"]: r for r in inputs["geometry"].to_pylist()}
        by_image: dict[str, list[dict]] = {}
        for o in inputs["objects"].to_pylist():
            by_image.setdefault(o["image_id"], []).append(o)
        for image_id, objs in by_image.items():
            if image_id in geometry:
                yield image_id, (images[image_id], geometry[image_id], objs)

    def process_group(self, group, config: Config) -> GroupOutput:
        image, geometry, objects = group
        return lift_image(self.ws, image, geometry, objects, self.generators,
                          config["candidates"].points, config.workspace.seed)  # type: ignore[attr-defined]
