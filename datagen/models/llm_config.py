"""Configuration of one OpenAI-compatible chat-completions endpoint ([llm] and [vlm] in datagen.toml).

Every field carries a ``description`` because the workspace writer emits it as a comment next to the
value in ``datagen.toml``; keep them short and self-contained.
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field, model_validator

from datagen.config import EnvVarName, HttpUrlOrEmpty, Section, check_order

EndpointKind = Literal["llm", "vlm"]



class LLMEndpointConfig(Section):
    """Where and how to call one OpenAI-compatible endpoint (OpenAI, vLLM, SGLang, Ollama)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @model_validator(mode="after")
    def _ordered(self) -> LLMEndpointConfig:
        check_order(self, "backoff_base_s", "backoff_max_s")
        return self

    base_url: HttpUrlOrEmpty = Field(
        "http://127.0.0.1:8000/v1",
        description="OpenAI-compatible API root, http(s)://host[:port][/path]; requests go to "
        "{base_url}/chat/completions; empty = not configured",
    )
    model: str = Field("gpt-4.1-mini", min_length=1, description="model name sent in every request")
    api_key_env: EnvVarName = Field(
        "OPENAI_API_KEY",
        description="name of the environment variable holding the API key; unset -> no Authorization header",
    )
    temperature: float = Field(0.0, ge=0.0, le=2.0, description="sampling temperature (0 = greedy)")
    max_tokens: int = Field(
        2048, ge=0, description="max completion tokens per reply; 0 = do not send (server default)"
    )
    timeout_s: float = Field(60.0, gt=0.0, le=3600.0, description="per-request timeout in seconds (connect/read/write)")
    max_retries: int = Field(5, ge=0, le=100, description="retries on HTTP 429, 5xx, timeouts and connection errors")
    backoff_base_s: float = Field(
        0.5, ge=0.0, description="exponential backoff base in seconds (full jitter: U(0, base*2^n))"
    )
    backoff_max_s: float = Field(
        30.0, ge=0.0, le=3600.0, description="cap on one backoff sleep, also caps a server's Retry-After"
    )
    max_concurrency: int = Field(8, ge=1, le=1024, description="max requests in flight at once")
    requests_per_minute: float = Field(
        600.0, ge=0.0, description="request-rate limit (token bucket); 0 = unlimited"
    )
    max_reasks: int = Field(
        2, ge=0, description="re-asks after a malformed or schema-invalid structured reply"
    )
    breaker_failures: int = Field(
        10, ge=0,
        description="circuit breaker: after this many consecutive connection failures or timeouts, stop "
        "the batch and record the requests not yet sent as not_sent; 0 = never stop",
    )


def llm_defaults() -> LLMEndpointConfig:
    """Defaults of the [llm] section: a text model for size priors and other text-only calls."""
    return LLMEndpointConfig()


def vlm_defaults() -> LLMEndpointConfig:
    """Defaults of the [vlm] section: a vision-language model for the VLM stages; no base_url (a VLM
    counts as configured only when one is set)."""
    return LLMEndpointConfig(base_url="", model="Qwen3.5-9B")
