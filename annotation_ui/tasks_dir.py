"""Reading a tasks DIR (what `datagen tasks build` writes, docs/human.md): the index, one JSON manifest per
batch and the PNGs they name.

The DIR holds only what a browser may see (no gold flag, generator or answer), so everything read here
may be sent to an annotator. The app serves only the images the manifests name, by their file name (a
content hash), so no URL reaches any other file.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from datagen.human import TaskDir, TaskDirError

IMAGE_NAME = re.compile(r"^[0-9a-f]{8,128}\.png$")
COLOR = re.compile(r"^#[0-9a-fA-F]{6}$")
LETTERS = ("A", "B", "C", "D", "E")


class TasksDirError(ValueError):
    """A tasks DIR that is missing or holds a manifest the app cannot serve (the message names the file)."""


@dataclass(frozen=True)
class CandidateImages:
    letter: str
    color: str  # "#rrggbb": the letter's wireframe colour in the overlay
    crop: str
    views: tuple[str, ...]


@dataclass(frozen=True)
class TaskPage:
    """One task as the browser sees it: image names (served under /img/) and the letters shown."""

    task_id: str
    category: str
    overlay: str
    candidates: tuple[CandidateImages, ...]

    @property
    def letters(self) -> tuple[str, ...]:
        return tuple(c.letter for c in self.candidates)


@dataclass(frozen=True)
class BatchManifest:
    batch_id: str
    kind: str  # main | screening
    tasks: tuple[TaskPage, ...]


@dataclass
class TasksDir:
    root: Path
    batches: dict[str, BatchManifest] = field(default_factory=dict)
    images: dict[str, Path] = field(default_factory=dict)  # file name -> path, only those manifests name

    @property
    def screening(self) -> list[BatchManifest]:
        return [b for b in self.batches.values() if b.kind == "screening"]

    @property
    def main(self) -> list[BatchManifest]:
        return [b for b in self.batches.values() if b.kind == "main"]


def _image(root: Path, manifest: Path, rel: object, images: dict[str, Path], where: str) -> str:
    if not isinstance(rel, str):
        raise TasksDirError(f"{manifest}: {where}: expected an image path, got {rel!r}")
    p = (root / rel).resolve()
    if root.resolve() not in p.parents or not IMAGE_NAME.match(p.name):
        raise TasksDirError(f"{manifest}: {where}: image {rel!r} is not a content-addressed PNG inside {root}")
    if not p.is_file():
        raise TasksDirError(f"{manifest}: {where}: image {rel!r} does not exist")
    images[p.name] = p
    return p.name


def load_tasks_dir(root: Path | str) -> TasksDir:
    """Read a tasks DIR (docs/human.md: ``index.json``, ``batches/<batch_id>.json``, ``images/``) through
    :class:`datagen.human.TaskDir`; raise :class:`TasksDirError` naming the file and task on anything the
    app cannot serve (an unknown kind, a letter outside A-E, an image outside DIR or missing)."""
    root = Path(root)
    try:
        td = TaskDir(root)
        index = td.index()
    except (TaskDirError, json.JSONDecodeError) as e:
        raise TasksDirError(str(e)) from None
    out = TasksDir(root=td.root)
    for entry in index.get("batches", []):
        batch_id = entry.get("batch_id")
        path = td.root / str(entry.get("manifest", ""))
        try:
            m = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise TasksDirError(f"{path}: not a readable JSON manifest (batch {batch_id!r} of index.json): "
                                f"{e}") from None
        kind, tasks = m.get("kind"), m.get("tasks")
        if m.get("batch_id") != batch_id:
            raise TasksDirError(f"{path}: batch_id {m.get('batch_id')!r}, index.json says {batch_id!r}")
        if kind not in ("main", "screening"):
            raise TasksDirError(f"{path}: batch {batch_id!r}: kind {kind!r} is not main or screening")
        if batch_id in out.batches:
            raise TasksDirError(f"{path}: batch {batch_id!r} is listed twice in index.json")
        pages = []
        for t in tasks or []:
            tid = t.get("task_id") if isinstance(t, dict) else None
            if not isinstance(tid, str) or not tid:
                raise TasksDirError(f"{path}: batch {batch_id!r}: a task without a task_id")
            cands = []
            for c in t.get("candidates") or []:
                letter = c.get("letter")
                if letter not in LETTERS or letter in {x.letter for x in cands}:
                    raise TasksDirError(f"{path}: task {tid!r}: letter {letter!r} is not one of A-E or repeats")
                color = c.get("color") if isinstance(c.get("color"), str) and COLOR.match(c["color"]) else "#777777"
                cands.append(CandidateImages(
                    letter=letter, color=color,
                    crop=_image(td.root, path, c.get("crop"), out.images, f"task {tid!r} letter {letter}"),
                    views=tuple(_image(td.root, path, v, out.images, f"task {tid!r} letter {letter}")
                                for v in c.get("views") or [])))
            if not cands:
                raise TasksDirError(f"{path}: task {tid!r} has no candidate")
            pages.append(TaskPage(task_id=tid, category=str(t.get("category") or ""),
                                  overlay=_image(td.root, path, t.get("image"), out.images, f"task {tid!r}"),
                                  candidates=tuple(cands)))
        if not pages:
            raise TasksDirError(f"{path}: batch {batch_id!r} has no task")
        out.batches[batch_id] = BatchManifest(batch_id=batch_id, kind=kind, tasks=tuple(pages))
    if not out.batches:
        raise TasksDirError(f"{td.root / 'index.json'} lists no batch; build them with `datagen tasks build`")
    return out
