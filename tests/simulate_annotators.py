"""Simulated annotators: judgement JSONL with known accuracy per annotator and known per-generator
preferences, driven by the library's reassignment rule the way the web app would drive it.

The simulator is the test's oracle: it reads the workspace's ``tasks`` (roles, letters, generators,
known answers), so it knows, for every assignment it makes, how many gold tasks it fails and what its
screening answers score, hence the verdict the rules must reach. Each annotator:

- ``gold_failures``: per main batch (cycling), how many of its gold tasks it fails (rated ``good_fit``
  with a letter); the others it rates ``unacceptable_3d``. A batch it fails >= 2 gold tasks of is
  answered carelessly (random letters and ratings): the rules must discard it, and nothing of it may
  reach the statistics.
- ``screening``: (known-bad tasks flagged unacceptable, known-bad rated good_fit among the others,
  known-best tasks answered with the right letter).

In batches it answers carefully, an annotator picks among the shown letters with the per-generator
``preference`` weights and rejects the chosen box by a per-generator quota: the k-th accepted choice of
generator g is rated unacceptable when round(k r_g) > round((k - 1) r_g), so after n choices exactly
round(n r_g) are rejected: the realised rate is within 0.5 / n of r_g.

Run as a script: ``python tests/simulate_annotators.py WS OUT.jsonl`` (the annotators of
:data:`DEFAULT_ANNOTATORS`).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.human.parts import read_rows
from datagen.human.rules import HumanState
from datagen.store import Workspace

# The paper's human rejection rates per generator (Table "Pipeline validation").
PAPER_REJECTION = {"sam3d": 0.173, "ransac_pca": 0.125, "detany3d": 0.429, "labelany3d": 0.213, "3dmood": 0.257}
PAPER_PREFERENCE = {"sam3d": 0.404, "ransac_pca": 0.282, "detany3d": 0.145, "labelany3d": 0.130, "3dmood": 0.038}
T0 = dt.datetime(2026, 3, 1, 9, 0, tzinfo=dt.UTC)


@dataclass(frozen=True)
class Annotator:
    annotator_id: str
    gold_failures: tuple[int, ...] = (0,)
    screening: tuple[int, int, int] = (3, 0, 7)  # (bad flagged, bad rated good_fit, best correct)

    def qualifies(self) -> bool:
        flagged, good_fit, correct = self.screening
        return flagged >= 2 and good_fit == 0 and correct >= 5


DEFAULT_ANNOTATORS = (
    Annotator("careful"),
    Annotator("edge_ok", gold_failures=(1,), screening=(2, 0, 5)),  # 1/5 gold failed; 2/3 and 5/7: qualifies
    Annotator("sloppy", gold_failures=(2,)),  # qualifies, then fails every batch at 2/5
    Annotator("mixed", gold_failures=(0, 3, 1)),
    Annotator("f1_fail", screening=(1, 0, 7)),  # 1/3 flagged
    Annotator("f1_goodfit", screening=(2, 1, 7)),  # 2/3 flagged but the third rated good_fit
    Annotator("f2_fail", screening=(3, 0, 4)),  # 4/7
)


@dataclass
class Simulation:
    judgements: list[dict] = field(default_factory=list)
    expected: dict[str, str] = field(default_factory=dict)  # assignment_id -> verdict the rules must give
    gold_failed: dict[str, int] = field(default_factory=dict)
    chosen: dict[str, list[int]] = field(default_factory=lambda: defaultdict(list))  # generator -> rejected 0/1
    open_tasks: list[str] = field(default_factory=list)
    n_assignments: int = 0

    def realised_rejection(self) -> dict[str, float]:
        return {g: sum(v) / len(v) for g, v in self.chosen.items() if v}

    def write_jsonl(self, path: Path | str) -> Path:
        p = Path(path)
        p.write_text("".join(json.dumps(j) + "\n" for j in self.judgements))
        return p


def simulate(ws: Workspace, annotators: tuple[Annotator, ...] = DEFAULT_ANNOTATORS,
             preference: dict[str, float] | None = None, rejection: dict[str, float] | None = None,
             seed: int = 0, max_rounds: int = 500) -> Simulation:
    """Let ``annotators`` work (round robin, one batch at a time, as the reassignment rule hands them out)
    until no one gets a batch; return their judgements and what the rules must conclude."""
    preference = preference or PAPER_PREFERENCE
    rejection = rejection or PAPER_REJECTION
    tasks = read_rows(ws, "tasks")
    state = HumanState.from_rows(tasks, read_rows(ws, "task_batches"))
    rng = np.random.default_rng(seed)
    sim = Simulation()
    count: dict[str, int] = defaultdict(int)
    n_main: dict[str, int] = defaultdict(int)
    now = T0
    for _ in range(max_rounds):
        progress = False
        for a in annotators:
            nb = state.next_batch(a.annotator_id, now)
            if nb.batch_id is None:
                continue
            progress = True
            aid = f"sim-{a.annotator_id}-{sim.n_assignments:04d}"
            sim.n_assignments += 1
            state.add_assignment({"assignment_id": aid, "batch_id": nb.batch_id, "annotator_id": a.annotator_id,
                                  "state": "active", "created_at": now, "updated_at": now, "expires_at": None})
            bt = sorted(state.batch_tasks(nb.batch_id).values(), key=lambda t: t["position"])
            if nb.kind == "screening":
                answers = _screening_answers(a, bt, rng)
                sim.expected[aid] = "qualified" if a.qualifies() else "not_qualified"
            else:
                k = a.gold_failures[n_main[a.annotator_id] % len(a.gold_failures)]
                n_main[a.annotator_id] += 1
                careful = k < 2
                answers = _main_answers(bt, k, careful, preference, rejection, count, sim, rng)
                sim.expected[aid] = "accepted" if careful else "discarded"
                sim.gold_failed[aid] = k
            for i, (t, (choice, quality)) in enumerate(zip(bt, answers, strict=True)):
                now += dt.timedelta(seconds=7)
                j = {"assignment_id": aid, "task_id": t["task_id"], "annotator_id": a.annotator_id,
                     "choice": choice, "quality": quality, "submitted_at": now.isoformat(),
                     "judgement_id": f"{aid}-{i:03d}"}
                sim.judgements.append(j)
                state.add_judgement({**j, "submitted_at": now})
            state.add_assignment({"assignment_id": aid, "batch_id": nb.batch_id, "annotator_id": a.annotator_id,
                                  "state": "completed", "created_at": now, "updated_at": now, "expires_at": None})
        if not progress:
            break
    sim.open_tasks = state.open_tasks()
    return sim


def _screening_answers(a: Annotator, tasks: list[dict], rng: np.random.Generator) -> list[tuple[str | None, str]]:
    flagged, good_fit, correct = a.screening
    out, n_bad, n_best = [], 0, 0
    for t in tasks:
        letters = [c["letter"] for c in t["candidates"]]
        if t["role"] == "screening_bad":
            if n_bad < flagged:
                out.append((letters[0], "unacceptable_3d"))
            elif n_bad < flagged + good_fit:
                out.append((letters[0], "good_fit"))
            else:
                out.append((letters[0], "acceptable"))
            n_bad += 1
        else:
            right = t["answer_letter"]
            wrong = [x for x in letters if x != right]
            out.append((right, "good_fit") if n_best < correct or not wrong else (wrong[0], "good_fit"))
            n_best += 1
    return out


def _main_answers(tasks: list[dict], k: int, careful: bool, preference: dict[str, float],
                  rejection: dict[str, float], count: dict[str, int], sim: Simulation,
                  rng: np.random.Generator) -> list[tuple[str | None, str]]:
    out, failed = [], 0
    for t in tasks:
        letters = [c["letter"] for c in t["candidates"]]
        if t["role"] == "gold":
            if failed < k:
                out.append((letters[0], "good_fit"))
                failed += 1
            else:
                out.append((None, "unacceptable_3d") if rng.random() < 0.3 else (letters[-1], "unacceptable_3d"))
            continue
        if not careful:
            out.append((str(rng.choice(letters)), str(rng.choice(["good_fit", "acceptable", "unacceptable_2d"]))))
            continue
        w = np.array([preference.get(c["generator"], 0.01) for c in t["candidates"]], float)
        c = t["candidates"][int(rng.choice(len(w), p=w / w.sum()))]
        g = c["generator"]
        count[g] += 1
        r = rejection.get(g, 0.2)
        rejected = math.floor(count[g] * r + 0.5) > math.floor((count[g] - 1) * r + 0.5)
        sim.chosen[g].append(int(rejected))
        quality = "unacceptable_3d" if rejected else ("good_fit" if count[g] % 2 else "acceptable")
        out.append((c["letter"], quality))
    return out


def main(argv: list[str]) -> int:
    ws = Workspace.open(argv[1])
    sim = simulate(ws)
    sim.write_jsonl(argv[2])
    print(f"{len(sim.judgements)} judgements of {sim.n_assignments} assignments -> {argv[2]}; "
          f"{len(sim.open_tasks)} tasks left open")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv))
