"""The tasks DIR: what a browser may see of the annotator tasks, and nothing else (docs/human.md).

```
DIR/index.json                      {"format": "datagen.tasks/1", "batches": [{batch_id, kind, n_tasks, manifest}]}
DIR/batches/<batch_id>.json         one manifest per batch (below)
DIR/images/<hh>/<blake2b-128>.png   content-addressed PNGs (overlays, crops, orthographic views)
```
A manifest lists, per task in the order shown: ``task_id``, the category's name, the overlay image,
and per letter its colour, its crop and its three orthographic views; every image is a DIR-relative
URL. It holds no gold flag, no generator, no candidate id, no answer and no annotation or image id:
the letter -> candidate mapping and the task roles live in the workspace's ``tasks`` table only.
:func:`leaks` checks a DIR for the words that must never appear in it.

Every file is written atomically (temp file + rename); PNGs are written once (same bytes, same name),
so builds into the same DIR share them.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from datagen.render.style import LETTER_RGB

FORMAT = "datagen.tasks/1"
INDEX = "index.json"
BATCHES = "batches"
IMAGES = "images"
# Words no file of a DIR may contain (case-insensitive): the gold flag and what would reveal an answer.
FORBIDDEN_WORDS = ("gold", "generator", "answer", "candidate_id", "annotation_id", "image_id",
                   "screening_bad", "screening_best", "perturbed")


class TaskDirError(ValueError):
    """A tasks DIR that is malformed or holds what it must not."""


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{uuid.uuid4().hex}.tmp"
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _png(image: np.ndarray) -> bytes:
    a = np.ascontiguousarray(image)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise TaskDirError(f"expected an (H, W, 3) uint8 image, got {a.dtype} {a.shape}")
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


class TaskDir:
    """A tasks DIR on disk (created on first write)."""

    def __init__(self, root: Path | str):
        self.root = Path(root).resolve()

    def write_png(self, image: np.ndarray) -> str:
        """Store an (H, W, 3) uint8 RGB image content-addressed; return its DIR-relative URL. Light zlib
        compression (level 1): a few times faster to write than level 6, ~30% larger files; equal arrays
        still give equal bytes."""
        data = _png(image)
        name = hashlib.blake2b(data, digest_size=16).hexdigest()
        rel = f"{IMAGES}/{name[:2]}/{name}.png"
        path = self.root / rel
        if not path.exists():
            _atomic_write(path, data)
        return rel

    def manifest_path(self, batch_id: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", batch_id):
            raise TaskDirError(f"batch id {batch_id!r} cannot name a manifest file")
        return f"{BATCHES}/{batch_id}.json"

    def write_manifest(self, batch: Any, tasks: Iterable[Any], category_names: dict[str, str] | None = None) -> str:
        """Write the manifest of ``batch`` (a task_batches row) from its ``tasks`` rows; return its DIR path."""
        m = manifest(batch, tasks, category_names)
        rel = self.manifest_path(m["batch_id"])
        _atomic_write(self.root / rel, json.dumps(m, indent=1).encode())
        return rel

    def write_index(self) -> Path:
        """Rewrite ``index.json`` from the manifests present (screening batches first, then by position)."""
        entries = []
        for p in sorted((self.root / BATCHES).glob("*.json")):
            m = json.loads(p.read_text())
            entries.append({"batch_id": m["batch_id"], "kind": m["kind"], "position": m["position"],
                            "n_tasks": len(m["tasks"]), "manifest": f"{BATCHES}/{p.name}"})
        entries.sort(key=lambda e: (e["kind"] != "screening", e["position"], e["batch_id"]))
        path = self.root / INDEX
        _atomic_write(path, json.dumps({"format": FORMAT, "batches": entries}, indent=1).encode())
        return path

    def index(self) -> dict:
        try:
            d = json.loads((self.root / INDEX).read_text())
        except FileNotFoundError:
            raise TaskDirError(f"{self.root} is not a tasks DIR (no {INDEX}); run `datagen tasks build`") from None
        if d.get("format") != FORMAT:
            raise TaskDirError(f"{self.root / INDEX}: format {d.get('format')!r}, this datagen reads {FORMAT!r}")
        return d

    def read_manifest(self, batch_id: str) -> dict:
        return json.loads((self.root / self.manifest_path(batch_id)).read_text())


def _g(row: Any, name: str) -> Any:
    v = row.get(name) if isinstance(row, dict) else getattr(row, name)
    return getattr(v, "value", v)


def manifest(batch: Any, tasks: Iterable[Any], category_names: dict[str, str] | None = None) -> dict:
    """The browser's view of one batch: only ids, URLs, letters, colours and the category's name."""
    names = category_names or {}
    rows = sorted(tasks, key=lambda t: _g(t, "position"))
    out_tasks = []
    for t in rows:
        cands = []
        for c in _g(t, "candidates"):
            letter = _g(c, "letter")
            cands.append({"letter": letter, "color": _hex(LETTER_RGB[letter]), "crop": _g(c, "crop_png"),
                          "views": list(_g(c, "view_pngs"))})
        cat = _g(t, "category_id")
        out_tasks.append({"task_id": _g(t, "task_id"), "category": names.get(cat, cat),
                          "image": _g(t, "overlay_png"), "letters": [c["letter"] for c in cands],
                          "candidates": cands})
    return {"format": FORMAT, "batch_id": _g(batch, "batch_id"), "kind": _g(batch, "kind"),
            "position": _g(batch, "position"), "tasks": out_tasks}


def leaks(root: Path | str, words: Iterable[str] = FORBIDDEN_WORDS, extra: Iterable[str] = ()) -> list[str]:
    """Every (file, word) of a DIR's text files that contains a forbidden word or one of ``extra`` (e.g.
    generator names, candidate ids), case-insensitive; an empty list when the DIR is clean."""
    pats = [w.lower() for w in (*words, *extra) if w]
    out = []
    for p in sorted(Path(root).rglob("*")):
        if not p.is_file() or p.suffix == ".png":
            continue
        text = p.read_text(errors="replace").lower()
        out += [f"{p}: {w!r}" for w in pats if w in text]
    return out
