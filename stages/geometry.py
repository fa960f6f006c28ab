"""Stage `geometry`: per image, metric depth, the working resolution, intrinsics and gravity
(:mod:`datagen.lifting.geometry`; each from the backends ``[geometry]`` names). It reads the
super-resolved image of stage ``superres`` when there is one (its size is the working resolution).
Images are processed in groups of ``geometry.batch_size`` (at least each backend's own
``batch_size``), and a model backend runs one batched call per ``batch_size`` images."""

from __future__ import annotations

from typing import Any

from datagen.config import Config, register_section
from datagen.engine.contract import GroupOutput, Resources, ShardStage, register_stage
from datagen.lifting.geometry import (
    GeometryBackends,
    GeometryConfig,
    geometry_batch,
    geometry_resources,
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
    # 4: the super-resolved image (stage superres) is the working resolution; per-backend batch sizes
    version = 4
    inputs = ("images", "image_sources", "superres")
    outputs = (GeometryRow,)
    config_section = "geometry"

    backends: GeometryBackends

    @classmethod
    def resources_for(cls, config: Config) -> Resources:
        return geometry_resources(config)

    def setup(self, config: Config) -> None:
        self.backends = load_geometry_backends(config, self.ws)
        self.warnings = list(self.backends.warnings)

    def backends_in_use(self) -> list[Any]:
        return self.backends.all()

    def groups(self, inputs, config):
        facts = merge_source_facts(inputs["image_sources"].to_pylist())
        sr = {r["image_id"]: r for r in inputs["superres"].to_pylist()}
        rows = [{**r, **facts.get(r["image_id"], {}), "superres": sr.get(r["image_id"])}
                for r in inputs["images"].to_pylist()]
        # A group holds at least one full batch of every backend ([geometry.<name>] batch_size).
        size = max([config["geometry"].batch_size] + [b.batch_size for b in self.backends.all()])  # type: ignore[attr-defined]
        for s in range(0, len(rows), size):
            batch = rows[s:s + size]
            yield batch[0]["image_id"], batch

    def process_group(self, group: list[dict[str, Any]], config: Config) -> GroupOutput:
        return geometry_batch(self.ws, group, config["geometry"], self.backends,  # type: ignore[arg-type]
                              config.workspace.seed)
