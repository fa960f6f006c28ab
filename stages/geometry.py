"""Stage `geometry`: per image, metric depth, the working resolution, intrinsics and gravity
(:mod:`datagen.lifting.geometry`; each from the backends ``[geometry]`` names). Images are processed in
batches of ``geometry.batch_size``, so a model backend runs one batched call per batch."""

from __future__ import annotations

from typing import Any

from datagen.config import Config, register_section
from datagen.engine.contract import GroupOutput, ShardStage, register_stage
from datagen.lifting.geometry import (
    GeometryBackends,
    GeometryConfig,
    geometry_batch,
    load_geometry_backends,
    merge_source_facts,
)
from datagen.models.registry import with_backend_sections
from schemas import GeometryRow

register_section("geometry", with_backend_sections(GeometryConfig, "geometry"))


@register_stage
class GeometryStage(ShardStage):
    name = "geometry"
    # 2: the floor plane is the lowest large surface (floor_max_below_share)
    # 3: ordered intrinsics / gravity backend lists; K_source / gravity_source are backend names
    version = 3
    inputs = ("images", "image_sources")
    outputs = (GeometryRow,)
    config_section = "geometry"

    backends: GeometryBackends

    def setup(self, config: Config) -> None:
        self.backends = load_geometry_backends(config, self.ws)
        self.warnings = list(self.backends.warnings)

    def groups(self, inputs, config):
        facts = merge_source_facts(inputs["image_sources"].to_pylist())
        rows = [{**r, **facts.get(r["image_id"], {})} for r in inputs["images"].to_pylist()]
        size = config["geometry"].batch_size  # type: ignore[attr-defined]
        for s in range(0, len(rows), size):
            batch = rows[s:s + size]
            yield batch[0]["image_id"], batch

    def process_group(self, group: list[dict[str, Any]], config: Config) -> GroupOutput:
        return geometry_batch(self.ws, group, config["geometry"], self.backends,  # type: ignore[arg-type]
                              config.workspace.seed)
