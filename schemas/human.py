"""Rows of the human branch: annotator tasks, batches, assignments, judgements, batch reviews and the
human selections (docs/human.md).

Who writes what:

- ``tasks``, ``task_batches``: ``datagen tasks build`` / ``tasks build-screening``. They hold the
  answer side of every task (which candidate each letter is, which tasks are gold, the known best
  letter of a screening task), so they stay in the workspace; the tasks DIR the browser sees holds
  none of it.
- ``assignments``, ``judgements``: the annotation web app (``annotation_ui``), append-only, one small
  part per write (:mod:`datagen.human.parts`); ``tasks ingest FILE`` adds judgements read from JSONL.
- ``batch_reviews``, ``selections_human``: ``tasks ingest`` (a recorded table stage) applying the gold,
  screening and reassignment rules of :mod:`datagen.human.rules`.

Times are UTC (``datetime`` with tzinfo); ids are strings.
"""

from __future__ import annotations

import datetime as dt
import enum

from pydantic import BaseModel, Field

from schemas.base import Row
from schemas.selection import Quality, SelectionHumanRow


class Letter(enum.StrEnum):
    A = "A"
    B = "B"
    C = "C"
    D = "D"
    E = "E"


class BatchKind(enum.StrEnum):
    main = "main"
    screening = "screening"


class TaskRole(enum.StrEnum):
    """What a task is for. Never written to the tasks DIR."""

    regular = "regular"  # a real annotation: the judgement becomes its selection
    gold = "gold"  # main batches: only known-bad candidates; passed when flagged unacceptable
    screening_bad = "screening_bad"  # screening Filter 1: only known-bad candidates
    screening_best = "screening_best"  # screening Filter 2: one candidate known best (answer_letter)


class AssignmentState(enum.StrEnum):
    """``active``: issued, being worked on (until ``expires_at``); ``completed``: every task answered;
    ``expired``: the deadline passed first; ``released``: given up (the annotator returned it)."""

    active = "active"
    completed = "completed"
    expired = "expired"
    released = "released"


class Verdict(enum.StrEnum):
    """A reviewed assignment. Main batches: accepted | discarded; screening: qualified | not_qualified."""

    accepted = "accepted"
    discarded = "discarded"
    qualified = "qualified"
    not_qualified = "not_qualified"


class TaskCandidate(BaseModel):
    """One letter of a task: what the annotator sees under it (DIR-relative PNGs) and what it is."""

    letter: Letter
    candidate_id: str | None = Field(
        None, description="the final_candidates row shown; null for a perturbed gold box or a screening "
        "task from another workspace")
    generator: str | None = Field(None, description="generator of the candidate; 'perturbed' for a gold box")
    origin: str = Field("candidate", description="candidate | gt (the ground-truth box: a screening task's "
                        "known best) | perturbed (a GT or selected box moved until clearly wrong)")
    perturbation: str | None = Field(None, description="how a perturbed box was moved, e.g. 'yaw+60deg'")
    iou3d_gt: float | None = Field(None, description="3D IoU with the ground-truth box, when there is one")
    crop_png: str = Field(description="DIR-relative path of the crop of its 2D projection")
    view_pngs: list[str] = Field(description="DIR-relative paths of the three orthographic point-cloud views")


class TaskRow(Row):
    """One annotator task: one annotation, its candidates under shuffled letters."""

    table_name = "tasks"
    primary_key = ("task_id",)
    partitioned = False

    task_id: str = Field(description="opaque id shown to the browser ('t' + 16 hex); reveals nothing")
    batch_id: str
    position: int = Field(description="0-based place in its batch (the order the annotator sees)")
    role: TaskRole
    split: str = Field(description="val | test | human_pool | screening: the split its image came from")
    image_id: str
    annotation_id: str | None = Field(None, description="this workspace's annotation; null for a screening "
                                      "task from another workspace (see source_workspace)")
    source_workspace: str | None = Field(None, description="the workspace a screening task was taken from")
    source_annotation_id: str | None = Field(None, description="the annotation in source_workspace")
    category_id: str
    box_xyxy: list[float] = Field(description="the target 2D box (XYXY px of the original image)")
    candidates: list[TaskCandidate] = Field(description="in letter order A, B, ...")
    answer_letter: Letter | None = Field(None, description="screening_best: the known best letter")
    overlay_png: str = Field(description="DIR-relative path of the reference image with every wireframe")
    seed: int
    created_at: dt.datetime


class TaskBatchRow(Row):
    """One batch of tasks: what one annotator does in one sitting (manifest ``batches/<batch_id>.json``)."""

    table_name = "task_batches"
    primary_key = ("batch_id",)
    partitioned = False

    batch_id: str = Field(description="'b' + 12 hex (main) or 's' + 12 hex (screening)")
    kind: BatchKind
    split: str = Field(description="the split(s) its images came from, comma-separated; 'screening'")
    position: int = Field(description="build order; the reassignment rule hands out lower positions first")
    n_tasks: int
    n_gold: int = Field(description="gold tasks among n_tasks (main); known-bad tasks (screening)")
    manifest: str = Field(description="DIR-relative path of the batch's JSON manifest")
    tasks_dir: str = Field(description="absolute path of the DIR it was written into")
    seed: int
    created_at: dt.datetime


class AssignmentRow(Row):
    """One batch handed to one annotator. Append-only: a state change is a new row with the same
    assignment_id and a later ``updated_at``; the latest row is the assignment's state
    (:func:`datagen.human.rules.latest_assignments`)."""

    table_name = "assignments"
    primary_key = ("assignment_id", "updated_at")
    partitioned = False

    assignment_id: str
    batch_id: str
    annotator_id: str = Field(description="the study platform's participant id (e.g. PROLIFIC_PID)")
    state: AssignmentState
    token_hash: str | None = Field(None, description="sha256 hex of the assignment token (the token itself "
                                   "is never stored); null for an assignment read from a JSONL file")
    created_at: dt.datetime
    expires_at: dt.datetime | None = None
    updated_at: dt.datetime
    external_ids: dict[str, str] = Field(default_factory=dict, description="e.g. STUDY_ID, SESSION_ID")


class JudgementRow(Row):
    """One annotator's answer to one task of one assignment (append-only).

    ``choice`` null: none acceptable. ``discarded`` / ``discard_reason`` are what the writer knew: the
    app writes False at submission; ``tasks ingest FILE`` writes the verdict of the gold / screening
    rule. The authoritative verdict of every assignment is its ``batch_reviews`` row."""

    table_name = "judgements"
    primary_key = ("judgement_id",)
    partitioned = False

    judgement_id: str
    assignment_id: str
    task_id: str
    annotator_id: str
    choice: Letter | None = Field(description="the best candidate's letter; null = none acceptable")
    quality: Quality
    submitted_at: dt.datetime
    discarded: bool = False
    discard_reason: str | None = None
    origin: str = Field("app", description="app | file:<name of the JSONL file it was read from>")


class BatchReviewRow(Row):
    """The gold or screening rule applied to one completed assignment (``tasks ingest``)."""

    table_name = "batch_reviews"
    primary_key = ("assignment_id",)
    partitioned = False

    assignment_id: str
    batch_id: str
    kind: BatchKind
    annotator_id: str
    verdict: Verdict
    reason: str | None = Field(None, description="why discarded / not qualified, e.g. 'gold_failed:2/5'")
    n_tasks: int
    n_gold: int
    n_gold_failed: int = Field(description="main: gold tasks not flagged unacceptable")
    n_bad_flagged: int | None = Field(None, description="screening Filter 1: known-bad tasks flagged")
    n_bad_good_fit: int | None = Field(None, description="screening Filter 1: known-bad tasks rated good_fit")
    n_best_correct: int | None = Field(None, description="screening Filter 2: known best chosen")
    n_best: int | None = None
    completed_at: dt.datetime | None = None


# The accepted human judgements as selections: the row model of ``selections_human`` is the selection
# module's (the ``selections`` view unions it with the other selecting stages' tables).
HumanSelectionRow = SelectionHumanRow
