"""A small annotation study written in the tasks DIR layout (manifests/*.json + content-addressed PNGs) with its
workspace tables (tasks, task_batches), and helpers that run the app's server in a subprocess."""

from __future__ import annotations

import datetime as dt
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from datagen.human import TaskDir, append_rows
from datagen.store import Workspace
from schemas.human import TaskBatchRow, TaskRow

REPO = Path(__file__).resolve().parents[1]
LETTERS = "ABCDE"
GENERATORS = ("sam3d", "ransac_pca", "detany3d", "labelany3d", "3dmood")


@dataclass
class StudyFixture:
    ws: Path
    tasks_dir: Path
    truth: dict[str, dict] = field(default_factory=dict)  # task_id -> {role, answer_letter, letters}
    batches: dict[str, dict] = field(default_factory=dict)  # batch_id -> {kind, task_ids}


def _png(rng: random.Random, out: TaskDir, size: tuple[int, int] = (48, 32)) -> str:
    return out.write_png(np.full((size[1], size[0], 3), [rng.randrange(256) for _ in range(3)], dtype=np.uint8))


def build_study(root: Path, main_batches: int = 2, main_tasks: int = 6, main_gold: int = 2,
                screening: bool = True, seed: int = 0) -> StudyFixture:
    """A workspace plus a tasks DIR in the documented layout, written with the library's writers (TaskDir,
    append_rows): one screening batch (3 known-bad + 7 with a known best letter) when ``screening``, and
    ``main_batches`` batches of ``main_tasks`` tasks, ``main_gold`` of them gold. Task rows carry made-up
    generators (never served); the images are flat colours."""
    rng = random.Random(seed)
    ws = Workspace.init(root / "ws")
    out = TaskDir(root / "tasks")
    fx = StudyFixture(ws.root, out.root)
    now = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    task_rows, batch_rows = [], []
    plan = [("screening-0001", "screening", 10, 3)] if screening else []
    plan += [(f"main-{k:04d}", "main", main_tasks, main_gold) for k in range(main_batches)]
    for pos, (batch_id, kind, n, n_special) in enumerate(plan):
        special = set(rng.sample(range(n), n_special))
        tasks = []
        for i in range(n):
            tid = f"{batch_id}:t{i:03d}"
            letters = list(LETTERS[: rng.randint(2, 5)])
            if kind == "screening":
                role = "screening_bad" if i in special else "screening_best"
            else:
                role = "gold" if i in special else "regular"
            answer = rng.choice(letters) if role == "screening_best" else None
            fx.truth[tid] = {"role": role, "answer_letter": answer, "letters": letters}
            cands = [{"letter": c, "candidate_id": f"cand:{tid}:{c}", "generator": rng.choice(GENERATORS),
                      "crop_png": _png(rng, out), "view_pngs": [_png(rng, out) for _ in range(3)]} for c in letters]
            tasks.append(TaskRow(task_id=tid, batch_id=batch_id, position=i, role=role,
                                 split="screening" if kind == "screening" else "val", image_id=f"img:{tid}",
                                 annotation_id=f"ann:{tid}", category_id="chair", box_xyxy=[0, 0, 10, 10],
                                 candidates=cands, answer_letter=answer, overlay_png=_png(rng, out, (320, 240)),
                                 seed=seed, created_at=now))
        batch = TaskBatchRow(batch_id=batch_id, kind=kind, split="screening" if kind == "screening" else "val",
                             position=pos, n_tasks=n, n_gold=n_special, manifest=out.manifest_path(batch_id),
                             tasks_dir=str(out.root), seed=seed, created_at=now)
        out.write_manifest(batch, tasks, {"chair": "chair"})
        task_rows += tasks
        batch_rows.append(batch)
        fx.batches[batch_id] = {"kind": kind, "task_ids": [t.task_id for t in tasks]}
    out.write_index()
    append_rows(ws, "tasks", task_rows, writer="build")
    append_rows(ws, "task_batches", batch_rows, writer="build")
    return fx


def good_answer(truth: dict) -> dict:
    """What a careful annotator answers: a known-bad task flagged unacceptable, the known best letter, and for a
    regular task its first letter."""
    if truth["role"] in ("gold", "screening_bad"):
        return {"choice": None, "quality": "unacceptable_3d"}
    if truth["role"] == "screening_best":
        return {"choice": truth["answer_letter"], "quality": "good_fit"}
    return {"choice": truth["letters"][0], "quality": "good_fit"}


def bad_answer(truth: dict) -> dict:
    """A careless annotator: always the first letter, always good_fit (fails gold and screening's Filter 1)."""
    return {"choice": truth["letters"][0], "quality": "good_fit"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``datagen serve-annotation`` in a subprocess on a free loopback port."""

    def __init__(self, fx: StudyFixture, env: dict[str, str] | None = None, log: Path | None = None):
        self.fx, self.port = fx, free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **(env or {})}
        self.log = log or (fx.ws.parent / f"server-{self.port}.log")
        self.proc: subprocess.Popen | None = None

    def start(self) -> Server:
        self._logf = open(self.log, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "datagen.cli", "serve-annotation", "-w", str(self.fx.ws), "--tasks",
             str(self.fx.tasks_dir), "--port", str(self.port)],
            cwd=REPO, env=self.env, stdout=self._logf, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log.read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server did not answer in 60 s: {self.log.read_text()[-2000:]}")

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()
        self._logf.close()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self._logf.close()

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class Annotator:
    """One simulated annotator: an HTTP client with its own cookies, following /start to its assignment."""

    def __init__(self, base_url: str, pid: str, timeout: float = 30):
        self.pid = pid
        self.client = httpx.Client(base_url=base_url, timeout=timeout, follow_redirects=False)
        self.token: str | None = None
        self.bodies: list[bytes] = []  # every response body this annotator received

    def get(self, url: str, **kw) -> httpx.Response:
        r = self.client.get(url, **kw)
        self.bodies.append(r.content)
        return r

    def post(self, url: str, **kw) -> httpx.Response:
        r = self.client.post(url, **kw)
        self.bodies.append(r.content)
        return r

    def start(self) -> str | None:
        r = self.get("/start", params={"PROLIFIC_PID": self.pid, "STUDY_ID": "s1", "SESSION_ID": "x"})
        if r.status_code != 302:
            self.token = None
            return None
        self.token = r.headers["location"].rsplit("/", 1)[1]
        return self.token

    def task(self, i: int) -> httpx.Response:
        return self.get(f"/api/a/{self.token}/tasks/{i}")

    def submit(self, i: int, answer: dict) -> httpx.Response:
        return self.post(f"/api/a/{self.token}/tasks/{i}", json=answer)

    def do_batch(self, truth: dict[str, dict], answer=good_answer) -> list[str]:
        """Open the batch page, answer every task (as the page does), open the done page; judgement ids."""
        assert self.get(f"/a/{self.token}").status_code == 200
        ids, i = [], 0
        while True:
            r = self.task(i)
            assert r.status_code == 200, r.text
            t = r.json()
            s = self.submit(i, answer(truth[t["task_id"]]))
            assert s.status_code == 200, s.text
            ids.append(s.json()["judgement_id"])
            if s.json()["done"]:
                break
            i += 1
        return ids

    def close(self) -> None:
        self.client.close()
