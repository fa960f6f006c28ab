"""Config sections of the VLM stages and the endpoint each one calls.

A VLM counts as configured only when a ``base_url`` is set: ``[vlm] base_url`` (env
``DATAGEN_VLM_BASE_URL``) or the stage's own ``base_url`` (``[depicted]``, ``[composite]``,
``[vlm_score]``; env ``DATAGEN__DEPICTED__BASE_URL`` etc.). The shipped default is empty, so
without one the VLM stages record themselves as skipped and the pipeline runs offline. Each stage
may also override ``model``, since the paper used one model for the filters (Qwen3.5-9B) and
another for scoring (a fine-tuned Molmo2).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from datagen.config import Config, HttpUrlOrEmpty, Section
from datagen.models.llm_config import LLMEndpointConfig
from datagen.models.registry import GeneratorNames

# No square brackets: the message is printed through rich, which would read "[vlm]" as markup.
NOT_CONFIGURED = "skipped: no VLM configured (vlm.base_url is empty; set it in datagen.toml or DATAGEN_VLM_BASE_URL)"


class _EndpointOverride(Section):
    model: str = Field("", description="model for this stage's requests; empty = [vlm] model")
    base_url: HttpUrlOrEmpty = Field("", description="endpoint for this stage; empty = [vlm] base_url")


class _Crop(Section):
    margin: float = Field(0.3, ge=0.0, le=5.0, description="crop margin around the 2D box, share of its width/height "
                          "on each side")
    out_side: int = Field(448, ge=64, le=4096, description="longer side of the crop sent to the VLM, px")


class DepictedConfig(_EndpointOverride, _Crop):
    """Depicted-object filter (paper: Qwen3.5-9B): pictures, posters, reflections, screens are not 3D objects."""

    prompt: str = Field("depicted", min_length=1, description="prompt file (datagen/prompts/<name>.vN.txt; "
                        "'depicted' = newest version, 'depicted.v1' pins one)")
    min_confidence: float = Field(0.5, ge=0.0, le=1.0, description="a 'depicted' verdict with at least this "
                                  "confidence fails the annotation")


class CompositeConfig(_EndpointOverride):
    """Composite-image filter (paper: Qwen3.5-9B): collages, grids, side-by-side images are removed."""

    @model_validator(mode="after")
    def _ordered(self) -> CompositeConfig:
        if self.seam_single_max >= self.seam_composite_min:
            raise ValueError(f"seam_single_max ({self.seam_single_max}) must be below seam_composite_min "
                             f"({self.seam_composite_min})")
        return self

    prompt: str = Field("composite", min_length=1, description="prompt file (datagen/prompts/<name>.vN.txt)")
    max_side: int = Field(768, ge=64, le=4096, description="the image is downscaled to this longer side before it "
                          "is sent, px")
    min_confidence: float = Field(0.5, ge=0.0, le=1.0, description="a 'composite' verdict with at least this "
                                  "confidence removes the image")
    precheck: bool = Field(True, description="CPU seam pre-check: answer clear cases without a call "
                           "(datagen/vlm/seams.py; measured in docs/vlm.md)")
    seam_composite_min: float = Field(0.9, gt=0.0, le=1.0, description="pre-check: a straight seam spanning at "
                                      "least this share of the image's rows or columns answers 'composite'")
    seam_single_max: float = Field(0.0, ge=0.0, le=1.0, description="pre-check: the strongest seam below this "
                                   "answers 'single image' without a call; 0 = never (every image without a clear "
                                   "seam is asked)")


class VlmScoreConfig(_EndpointOverride, _Crop):
    """Six-criteria scoring of each candidate surviving ``cap`` (paper: fine-tuned Molmo2)."""

    scorer: Literal["auto", "vlm", "geometric"] = Field(
        "auto", description="auto: vlm when a VLM is configured, else geometric when the scorer.geometric backend "
        "is implemented, else the stage is skipped | vlm | geometric")
    prompt: str = Field("vlm_score", min_length=1, description="prompt file (datagen/prompts/<name>.vN.txt)")
    small_objects: bool = Field(True, description="also score the candidates of objects that failed only "
                                "small_object (capped like the others), for small_upgrade")


class VlmSelectConfig(Section):
    """VLM selection: the highest-scoring candidate of each annotation without a human selection."""

    total_greater_than: int = Field(10, ge=0, le=11, description="keep the best candidate when its total is greater "
                                    "than this (paper: > 10, i.e. 11 of 11)")


class SmallUpgradeConfig(Section):
    """Re-admits objects flagged small_object (2D area < 0.5% of the image) by their scores (paper appendix)."""

    min_total: int = Field(10, ge=0, le=11, description="a candidate qualifies with a total of at least this "
                           "(paper: >= 10)")
    category: int = Field(1, ge=0, le=1, description="required category sub-score (paper: = 1)")
    generators: GeneratorNames = Field(["labelany3d", "sam3d", "ransac_pca"], description="generators whose "
                                       "candidates qualify (paper: LabelAny3D, SAM-3D, RANSAC-PCA)")
    iou_at_min_total: float = Field(0.5, ge=0.0, le=1.0, description="at total = min_total also require the projected "
                                    "box's 2D IoU with the annotation box >= this (paper: 0.5; a higher total is "
                                    "exempt)")
    per_category_cap: int = Field(1500, ge=0, description="at most this many upgrades per category, whole images at "
                                  "a time (paper: 1,500); 0 = no cap")


def endpoint(config: Config, section: str | None) -> LLMEndpointConfig | None:
    """The endpoint stage section ``section`` calls: ``[vlm]`` with the section's model / base_url
    overrides; None when no base_url is set anywhere (not configured)."""
    base: LLMEndpointConfig = config["vlm"]  # type: ignore[assignment]
    updates = {}
    if section is not None:
        sec = config[section]
        if getattr(sec, "base_url", ""):
            updates["base_url"] = sec.base_url
        if getattr(sec, "model", ""):
            updates["model"] = sec.model
    ep = LLMEndpointConfig(**{**base.model_dump(), **updates})
    return ep if ep.base_url else None
