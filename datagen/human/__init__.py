"""The human branch as a library (docs/human.md): the gold, screening and reassignment rules
(:mod:`datagen.human.rules`), append-only atomic writers of the app's tables
(:mod:`datagen.human.parts`) and the tasks DIR the browser sees (:mod:`datagen.human.taskdir`).

The web app (``annotation_ui``) and ``datagen tasks ingest`` use these same functions.
"""

from datagen.human.parts import (
    append_assignments,
    append_judgements,
    append_rows,
    hash_token,
    new_id,
    new_token,
    now_utc,
    read_rows,
    read_state,
)
from datagen.human.rules import (
    GOLD_FAIL_LIMIT,
    QUALITIES,
    SCREEN_MIN_BAD_FLAGGED,
    SCREEN_MIN_BEST_CORRECT,
    GoldResult,
    HumanState,
    NextBatch,
    Review,
    RuleError,
    ScreeningResult,
    answer_problem,
    first_judgements,
    flags_unacceptable,
    gold_check,
    is_open,
    latest_assignments,
    review_assignment,
    screening_check,
    task_letters,
)
from datagen.human.taskdir import FORBIDDEN_WORDS, TaskDir, TaskDirError, leaks, manifest

__all__ = [
    "FORBIDDEN_WORDS",
    "GOLD_FAIL_LIMIT",
    "QUALITIES",
    "SCREEN_MIN_BAD_FLAGGED",
    "SCREEN_MIN_BEST_CORRECT",
    "GoldResult",
    "HumanState",
    "NextBatch",
    "Review",
    "RuleError",
    "ScreeningResult",
    "TaskDir",
    "TaskDirError",
    "answer_problem",
    "append_assignments",
    "append_judgements",
    "append_rows",
    "first_judgements",
    "flags_unacceptable",
    "gold_check",
    "hash_token",
    "is_open",
    "latest_assignments",
    "leaks",
    "manifest",
    "new_id",
    "new_token",
    "now_utc",
    "read_rows",
    "read_state",
    "review_assignment",
    "screening_check",
    "task_letters",
]
