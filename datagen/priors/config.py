"""Config sections ``[priors]``, ``[llm]`` and ``[vlm]``, and the size-prior prompt.

``[llm]`` and ``[vlm]`` are the two OpenAI-compatible endpoints (``LLMEndpointConfig``); they are
registered here as subclasses only so that their defaults differ (a text model for priors, a
vision-language model for scoring). ``DATAGEN_LLM_*`` / ``DATAGEN_VLM_*`` environment variables
override them (``datagen.config.env_overrides``).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from datagen.config import HttpUrlOrEmpty, Section, register_section
from datagen.models.llm_config import LLMEndpointConfig, vlm_defaults

PROMPT_VERSION = "v1"

SYSTEM_PROMPT = (
    "You are an expert on the physical dimensions of real-world objects. Given an object category, "
    "you describe the 3D bounding box that tightly encloses one instance of it, in metres, by its three "
    "edge lengths sorted from shortest to longest. Give generous ranges that cover nearly every real "
    "instance, small and large variants alike: the ranges are used to catch clearly wrong 3D boxes "
    "(sizes off by a large factor, e.g. a cup two metres tall), not borderline ones. "
    "Reply with a single JSON object only, no prose and no code fences."
)

USER_PROMPT = (
    'Object category: "{name}"{synonyms}.\n'
    "What is the physical 3D bounding-box size of one instance, in metres? Give:\n"
    "- shortest_min, shortest_max, middle_min, middle_max, longest_min, longest_max: the range of each "
    "sorted box axis (shortest <= middle <= longest), in metres;\n"
    "- is_flat: true when one dimension is negligible next to the other two (a rug, a sheet of paper, "
    "a picture frame);\n"
    "- is_elongated: true when one dimension is much longer than the other two (a pole, a pen, a "
    "baseball bat);\n"
    "- max_depth_width_ratio: the largest ratio of the box's extent along the viewing direction (depth) "
    "to its horizontal extent in the image (width) that can occur when the object is photographed from "
    "any natural viewpoint;\n"
    '- size_class: "fixed" when instances have nearly the same size (a soda can, a tennis ball), '
    '"variable" when the size varies a lot (a table, a dog, a building).'
)


class PriorsConfig(Section):
    """Per-category 3D size priors: builtin file, user imports (`datagen priors import`), LLM estimates."""

    backend: Literal["builtin", "llm"] = Field(
        "builtin",
        description="builtin: the priors stage never calls a model | llm: it asks [llm] about categories lacking a "
        "user or current LLM prior",
    )
    builtin: bool = Field(True, description="use the packaged builtin priors for categories with no user/LLM prior")
    builtin_file: str = Field("", description="builtin priors JSON replacing the packaged one (empty = packaged)")
    prompt_version: str = Field(
        PROMPT_VERSION, min_length=1, description="label stored with each LLM prior; bump to re-estimate all"
    )
    system_prompt: str = Field(SYSTEM_PROMPT, min_length=1, description="system message of every size-prior request")
    user_prompt: str = Field(USER_PROMPT, description="user message; {name} and {synonyms} are filled per category")
    temperature: float = Field(0.0, ge=0.0, le=2.0, description="sampling temperature of size-prior requests")
    offline: bool = Field(False, description="priors stage with backend llm: answer only from the LLM cache")

    @field_validator("user_prompt")
    @classmethod
    def _names_the_category(cls, text: str) -> str:
        if "{name}" not in text:
            raise ValueError("must contain {name} (else every category gets the same question)")
        return text


class LLMSection(LLMEndpointConfig):
    """Text LLM endpoint (size priors and other text-only calls): OpenAI, vLLM, SGLang, Ollama."""


class VLMSection(LLMEndpointConfig):
    """Vision-language model endpoint of the VLM stages (depicted, composite, vlm_score): OpenAI, vLLM,
    SGLang, Ollama. Configured only when base_url is set (here or DATAGEN_VLM_BASE_URL): the shipped
    default is empty, so the VLM stages are skipped and the pipeline runs offline."""

    base_url: HttpUrlOrEmpty = Field(
        vlm_defaults().base_url,
        description="OpenAI-compatible API root, http(s)://host[:port][/path]; empty (the default) = no VLM "
        "configured: the VLM stages are recorded as skipped",
    )
    model: str = Field(vlm_defaults().model, description="model name sent in every request")


register_section("llm", LLMSection)
register_section("vlm", VLMSection)
register_section("priors", PriorsConfig)
