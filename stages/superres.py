"""Stage `superres`: per image, a super-resolved image for the geometry stage (:mod:`datagen.lifting.superres`),
from the backend ``[superres] backend`` names (``none`` by default: no pixels are read). Its output
size is the image's working resolution; ``geometry`` reads this stage's table, so it runs first."""

from __future__ import annotations

from typing import Any

from datagen.config import Config, register_section
from datagen.engine.contract import GroupOutput, Resources, ShardStage, register_stage
from datagen.lifting.superres import NONE, SuperResConfig, superres_batch
from datagen.models.base import SuperResBackend
from datagen.models.registry import backend_settings, get_backend, with_backend_sections
from schemas import SuperResRow

register_section("superres", with_backend_sections(SuperResConfig, "superres"))


@register_stage
class SuperResStage(ShardStage):
    name = "superres"
    version = 1
    inputs = ("images",)
    outputs = (SuperResRow,)
    config_section = "superres"

    backend: SuperResBackend | None = None

    @classmethod
    def resources_for(cls, config: Config) -> Resources:
        name = config["superres"].backend  # type: ignore[attr-defined]
        if name == NONE:
            return Resources()
        b = get_backend("superres", name)
        return b.resources_for(backend_settings(config, b))

    def setup(self, config: Config) -> None:
        name = config["superres"].backend  # type: ignore[attr-defined]
        if name == NONE:
            self.backend = None
            return
        cls = get_backend("superres", name)
        backend = cls(backend_settings(config, cls), self.ws)
        backend.setup(config)  # raises, naming the missing package, library or checkpoint
        self.backend = backend  # type: ignore[assignment]

    def backends_in_use(self) -> list[Any]:
        return [self.backend] if self.backend is not None else []

    def groups(self, inputs, config):
        rows = inputs["images"].to_pylist()
        cfg: SuperResConfig = config["superres"]  # type: ignore[assignment]
        size = max(cfg.batch_size, self.backend.batch_size if self.backend is not None else 1)
        for s in range(0, len(rows), size):
            yield rows[s]["image_id"], rows[s:s + size]

    def process_group(self, group: list[dict[str, Any]], config: Config) -> GroupOutput:
        return superres_batch(self.ws, group, config["superres"], self.backend)  # type: ignore[arg-type]
