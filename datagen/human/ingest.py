"""`datagen tasks ingest`: judgements read from JSONL files, the gold and screening rules applied, accepted
judgements turned into selections (stage ``tasks_ingest``).

Two steps:

1. :func:`read_judgement_files` (``tasks ingest FILE...``): each line one judgement
   ``{assignment_id, task_id, annotator_id, choice: "A".."E" | null, quality, submitted_at}`` (an optional
   ``judgement_id``; without one it is a hash of the line's fields, so a file read twice adds nothing).
   A bad line (not JSON, a missing or bad field, an unknown task, a letter the task does not show, a task
   outside its assignment's batch) is recorded in ``errors`` (stage ``tasks_ingest``, key
   ``<file>:<line>``) and skipped. The rest are appended to ``judgements`` (writer ``file``), with
   ``discarded`` / ``discard_reason`` set by the rules over everything known, and ``origin`` ``file:<name>``.
2. :func:`run_tasks_ingest` (the table stage, also run by ``datagen run``): the rules of
   :mod:`datagen.human.rules` over every task, batch, assignment and judgement → ``batch_reviews`` (one
   row per completed assignment) and ``selections_human`` (one row per regular task of each batch's
   accepted assignment: method ``human``, the chosen letter's candidate, the quality; choice null =
   none acceptable: candidate null and, unless rated ``unacceptable_2d``, quality ``unacceptable_3d``).
   ``annotation_status`` turns ``unacceptable_*`` into ignore3D with reason ``human:unacceptable_3d`` /
   ``human:unacceptable_2d``.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from datagen.config import Config
from datagen.engine.contract import TableOutcome
from datagen.engine.records import write_table_errors
from datagen.human.parts import append_rows, read_rows
from datagen.human.rules import HumanState, RuleError, answer_problem
from datagen.store import Workspace
from schemas import ErrorRow, rows_to_table
from schemas.human import BatchReviewRow, HumanSelectionRow, JudgementRow

STAGE = "tasks_ingest"
FILE_FIELDS = ("assignment_id", "task_id", "annotator_id", "choice", "quality", "submitted_at")


@dataclass
class FileReport:
    files: list[str]
    read: int = 0
    added: int = 0
    already: int = 0
    errors: list[ErrorRow] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"{self.read} judgements read from {len(self.files)} file(s): {self.added} added, {self.already} "
               f"already in the workspace, {len(self.errors)} bad lines skipped"]
        out += [f"  {e.key}: {e.message}" for e in self.errors[:10]]
        return out


def _judgement_id(d: dict) -> str:
    key = json.dumps([str(d.get(k)) for k in FILE_FIELDS])
    return "jf" + hashlib.blake2b(key.encode(), digest_size=12).hexdigest()


def _state_with(ws: Workspace, gold_fail_limit: int, errors: list[tuple[Any, str]] | None = None) -> HumanState:
    return HumanState.from_rows(read_rows(ws, "tasks"), read_rows(ws, "task_batches"), read_rows(ws, "assignments"),
                                read_rows(ws, "judgements"), gold_fail_limit, errors=errors)


def read_judgement_files(ws: Workspace, files: Sequence[Path | str], gold_fail_limit: int = 2) -> FileReport:
    """Validate and append the judgements of JSONL ``files`` (see the module docstring)."""
    rep = FileReport([str(f) for f in files])
    state = _state_with(ws, gold_fail_limit)
    known = {r["judgement_id"] for r in read_rows(ws, "judgements")}
    new: list[dict] = []
    for f in files:
        path = Path(f)
        try:
            lines = path.read_text().splitlines()
        except OSError as e:
            rep.errors.append(ErrorRow(stage=STAGE, key=str(path), kind="unreadable_file", message=f"{path}: {e}",
                                       file=str(path)))
            continue
        for n, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            key = f"{path.name}:{n}"

            def bad(kind: str, msg: str, key=key, where=f"{path} line {n}", file=str(path)) -> None:
                rep.errors.append(ErrorRow(stage=STAGE, key=key, kind=kind, message=f"{where}: {msg}", file=file))

            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                bad("bad_json", f"not JSON: {e}")
                continue
            if not isinstance(d, dict):
                bad("bad_json", "not a JSON object")
                continue
            rep.read += 1
            missing = [k for k in FILE_FIELDS if k not in d]
            if missing:
                bad("missing_field", f"missing {', '.join(missing)}")
                continue
            extra = sorted(set(d) - {*FILE_FIELDS, "judgement_id"})
            if extra:
                bad("unknown_field", f"unknown field(s) {', '.join(extra)}")
                continue
            row = {k: d[k] for k in FILE_FIELDS}
            row["judgement_id"] = str(d.get("judgement_id") or _judgement_id(d))
            row["origin"] = f"file:{path.name}"
            try:
                j = JudgementRow.model_validate(row)
            except ValidationError as e:
                first = e.errors()[0]
                bad("bad_value", f"{'.'.join(map(str, first['loc']))}: {first['msg']} (got {first.get('input')!r})")
                continue
            if j.submitted_at.tzinfo is None:
                j = j.model_copy(update={"submitted_at": j.submitted_at.replace(tzinfo=dt.UTC)})
            if j.judgement_id in known:
                rep.already += 1
                continue
            task = state.tasks.get(j.task_id)
            if task is None:
                bad("unknown_task", f"task_id {j.task_id!r} is not a task of workspace {ws.root}")
                continue
            problem = answer_problem(task, j.choice, j.quality)
            if problem:
                bad("bad_answer", problem)
                continue
            d2 = j.model_dump()
            try:
                counted = state.add_judgement(d2)
            except RuleError as e:
                bad("rule", str(e))
                continue
            known.add(j.judgement_id)
            if counted is d2:
                new.append(d2)
            else:
                rep.already += 1  # a second answer to the same (assignment, task): the first counts
    verdicts = {r.assignment_id: r for r in state.final_reviews()}
    for d2 in new:
        r = verdicts.get(d2["assignment_id"])
        if r is not None and r.verdict in ("discarded", "not_qualified"):
            d2["discarded"], d2["discard_reason"] = True, r.reason or str(r.verdict)
    append_rows(ws, "judgements", new, writer="file")
    rep.added = len(new)
    # Bad lines of files are this command's, not the stage's: they go into their own errors part.
    if rep.errors:
        stamp = hashlib.blake2b("".join(rep.files).encode(), digest_size=6).hexdigest()
        ws.write_part("errors", f"{STAGE}_files-{stamp}.parquet", rows_to_table(ErrorRow, rep.errors))
    return rep


def selection_rows(state: HumanState) -> list[HumanSelectionRow]:
    """One ``selections_human`` row per regular task of each main batch's accepted assignment."""
    out: dict[str, HumanSelectionRow] = {}
    for j in state.accepted_judgements():
        t = state.tasks[j["task_id"]]
        aid = t["annotation_id"]
        if aid is None or aid in out:
            continue
        choice, quality = j["choice"], j["quality"]
        cand = None
        if choice is not None:
            cand = next(c["candidate_id"] for c in t["candidates"] if c["letter"] == choice)
        elif quality not in ("unacceptable_3d", "unacceptable_2d"):
            quality = "unacceptable_3d"  # none acceptable, whatever the rating said
        out[aid] = HumanSelectionRow(annotation_id=aid, candidate_id=cand, method="human", quality=quality,
                                     reasons=[] if choice is not None else ["human:none_acceptable"],
                                     annotator_id=j["annotator_id"], batch_id=t["batch_id"], task_id=t["task_id"],
                                     judgement_id=j["judgement_id"])
    return [out[k] for k in sorted(out)]


def run_tasks_ingest(ws: Workspace, config: Config) -> TableOutcome:
    """The ``tasks_ingest`` stage: write ``batch_reviews`` and ``selections_human`` (part
    ``tasks_ingest-table.parquet``), record rule errors; return counts and summary lines."""
    cfg = config["tasks"]
    problems: list[tuple[Any, str]] = []
    state = _state_with(ws, cfg.gold_fail_limit, problems)
    reviews = state.final_reviews()
    part = f"{STAGE}-table.parquet"
    ws.write_part("batch_reviews", part, rows_to_table(BatchReviewRow, [BatchReviewRow(**r.as_row())
                                                                         for r in reviews]))
    sel = selection_rows(state)
    ws.write_part("selections_human", part, rows_to_table(HumanSelectionRow, sel))
    errors = [ErrorRow(stage=STAGE, key=str(j.get("judgement_id") if isinstance(j, dict) else j), kind="rule",
                       message=msg) for j, msg in problems]
    write_table_errors(ws, STAGE, errors)
    by = {}
    for r in reviews:
        by[(r.kind, str(r.verdict))] = by.get((r.kind, str(r.verdict)), 0) + 1
    n_regular = sum(1 for t in state.tasks.values() if t["role"] == "regular")
    open_ = len(state.open_tasks())
    lines = [", ".join(f"{k} {v}: {n}" for (k, v), n in sorted(by.items())) or "no completed assignment yet",
             f"{len(sel)} human selections ({sum(s.quality.startswith('unacceptable') for s in sel)} rated "
             f"unacceptable); {n_regular - open_} of {n_regular} tasks have an accepted judgement, {open_} open"]
    return TableOutcome(rows=len(sel) + len(reviews), errors=len(errors),
                        summary={"lines": lines, "open_tasks": open_, "selections": len(sel)})
