"""Per-category 3D size priors (table ``size_priors``): LLM estimates, user files, a builtin file.

Library API (the CLI's ``datagen priors ...`` commands call these):

- ``estimate_priors(ws, config, offline=False, progress=True) -> PriorsReport``
- ``import_priors(ws, path, origin="user")`` / ``export_priors(ws, path)`` (CSV or JSON)
- ``load_builtin_priors(ws)``: copy the packaged builtin priors into the table
- ``effective_priors(ws, config)``: one prior per category, user > llm > builtin
- ``OMNI3D_CATEGORIES``: Omni3D's 98 category names (the builtin file covers all but ``dontcare``)

Config sections ``[priors]``, ``[llm]`` and ``[vlm]`` are registered on import.
"""

from datagen.priors.config import PROMPT_VERSION, SYSTEM_PROMPT, USER_PROMPT, LLMSection, PriorsConfig, VLMSection
from datagen.priors.estimate import (
    CACHE_FILE,
    Category,
    PriorsReport,
    SizePriorReply,
    estimate_priors,
    prior_request,
    vocabulary,
)
from datagen.priors.omni3d import OMNI3D_CATEGORIES, OMNI3D_EVAL_CATEGORIES, OMNI3D_IGNORE_LABELS
from datagen.priors.table import (
    BUILTIN_PRIORS_PATH,
    PriorsFileError,
    all_priors,
    builtin_prior_rows,
    effective_priors,
    export_priors,
    import_priors,
    load_builtin_priors,
    priors_digest,
    read_prior_records,
    read_priors,
)

__all__ = [
    "BUILTIN_PRIORS_PATH",
    "CACHE_FILE",
    "PROMPT_VERSION",
    "SYSTEM_PROMPT",
    "USER_PROMPT",
    "Category",
    "LLMSection",
    "OMNI3D_CATEGORIES",
    "OMNI3D_EVAL_CATEGORIES",
    "OMNI3D_IGNORE_LABELS",
    "PriorsConfig",
    "PriorsFileError",
    "PriorsReport",
    "SizePriorReply",
    "VLMSection",
    "all_priors",
    "builtin_prior_rows",
    "effective_priors",
    "estimate_priors",
    "export_priors",
    "import_priors",
    "load_builtin_priors",
    "prior_request",
    "priors_digest",
    "read_prior_records",
    "read_priors",
    "vocabulary",
]
