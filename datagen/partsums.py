"""The size and checksum of every committed table part, in a sidecar next to it.

``tables/<table>/_sums/<part>.json`` holds ``{"part", "size", "sha256", "written_at", ...}`` (ingest
parts add their batch, kind, source, file and split), written when the part is committed and
checkable by hand (``sha256sum``). Views read ``tables/<table>/*.parquet``, so the sidecar folder is
invisible to DuckDB.

Commit order, so that a crash at any point never makes an intact part look damaged: the sidecar of
the part being replaced is removed, the part is renamed into place, then its new sidecar is written
(itself atomically). A crash in between leaves a part without a sidecar, which is checked the way a
part written before checksums existed is (Parquet magic and footer; ``datagen verify`` decodes it and
``--repair`` records its checksum). Removing a part removes its sidecar first, for the same reason.

Two levels of checking: :func:`quick_problem` (a stat, the recorded size, the Parquet magic at both
ends and the footer length: catches truncation and most damage for the price of two small reads;
``status`` and every run use it) and :func:`full_problem` (the whole file's sha256, or a full decode
of a part without a sidecar; ``datagen verify``). This module imports nothing of datagen's, so the
store can use it.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import re
import uuid
from pathlib import Path
from typing import Any

SUMS_DIR = "_sums"
MAGIC = b"PAR1"
_CHUNK = 1 << 20
_PART_IN_MESSAGE = re.compile(r"(/[^'\"\s]*?/tables/[^/'\"\s]+/[^/'\"\s]+\.parquet)")


def damage_hint(message: str) -> str:
    """For an error message that names a table part (a read that failed on it): the command that finds
    and repairs damaged parts, as a suffix; "" when the message names none."""
    m = _PART_IN_MESSAGE.search(message)
    if m is None:
        return ""
    root = Path(m.group(1)).parent.parent.parent
    return f"; a table part cannot be read: `datagen verify -w {root} --repair` checks and repairs it"


def sidecar_path(part: Path) -> Path:
    return part.parent / SUMS_DIR / f"{part.name}.json"


def part_of_sidecar(sidecar: Path) -> Path:
    """The part a sidecar describes (``_sums/x.parquet.json`` -> ``x.parquet``)."""
    return sidecar.parent.parent / sidecar.name.removesuffix(".json")


def digest(path: Path) -> tuple[int, str]:
    """(size in bytes, sha256 hex) of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
            n += len(chunk)
    return n, h.hexdigest()


def _write_sidecar(dest: Path, size: int, sha: str, extra: dict[str, Any] | None) -> None:
    side = sidecar_path(dest)
    side.parent.mkdir(exist_ok=True)
    body = {"part": dest.name, "size": size, "sha256": sha,
            "written_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), **(extra or {})}
    tmp = side.parent / f".{uuid.uuid4().hex}.tmp"
    tmp.write_text(json.dumps(body))
    os.replace(tmp, side)


def commit(src: Path, dest: Path, extra: dict[str, Any] | None = None) -> Path:
    """Rename the finished file ``src`` to the part ``dest`` and record its size and checksum."""
    size, sha = digest(src)
    sidecar_path(dest).unlink(missing_ok=True)
    os.replace(src, dest)
    _write_sidecar(dest, size, sha, extra)
    return dest


def record(part: Path, extra: dict[str, Any] | None = None) -> None:
    """Record the checksum of a part as it is now (``datagen verify --repair`` for a part that has none)."""
    size, sha = digest(part)
    _write_sidecar(part, size, sha, extra)


def remove(part: Path) -> None:
    """Delete a part and its sidecar (the sidecar first: a crash in between leaves a part without one)."""
    sidecar_path(part).unlink(missing_ok=True)
    part.unlink(missing_ok=True)


def read_sidecar(part: Path) -> dict[str, Any] | None:
    """A part's sidecar, or None when it has none or it cannot be parsed (then it is checked like a part
    without one)."""
    try:
        d = json.loads(sidecar_path(part).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(d, dict) or not isinstance(d.get("size"), int) or not isinstance(d.get("sha256"), str):
        return None
    return d


def quick_problem(part: Path, size: int | None, sidecar: dict[str, Any] | None) -> str | None:
    """What is wrong with a part, from its size (None: the file is missing), its sidecar and the Parquet
    magic and footer length; None when nothing is."""
    if size is None:
        return "missing: the file is gone, though its checksum was recorded when it was written" if sidecar else None
    if sidecar is not None and sidecar["size"] != size:
        if size < sidecar["size"]:
            return f"truncated: {size} of {sidecar['size']} bytes"
        return f"changed: {size} bytes, {sidecar['size']} when it was written"
    if size < 2 * len(MAGIC) + 4:
        return f"not a Parquet file: {size} bytes"
    try:
        with open(part, "rb") as f:
            head = f.read(len(MAGIC))
            f.seek(size - 8)
            tail = f.read(8)
    except OSError as e:
        return f"unreadable: {e.strerror or e}"
    if head != MAGIC:
        return "not a Parquet file: no magic bytes at its start"
    if tail[4:] != MAGIC:
        return "damaged: no Parquet footer at its end (truncated?)"
    footer = int.from_bytes(tail[:4], "little")
    if footer <= 0 or footer > size - 2 * len(MAGIC) - 4:
        return f"damaged: footer length {footer} does not fit in {size} bytes"
    return None


def full_problem(part: Path, sidecar: dict[str, Any] | None) -> str | None:
    """:func:`quick_problem`, then the whole file: its sha256 against the sidecar's, or (no sidecar) a
    decode of every row group."""
    try:
        size: int | None = part.stat().st_size
    except FileNotFoundError:
        size = None
    if (problem := quick_problem(part, size, sidecar)) is not None or size is None:
        return problem
    if sidecar is not None:
        _, sha = digest(part)
        if sha != sidecar["sha256"]:
            return f"checksum mismatch: sha256 {sha[:16]}..., {sidecar['sha256'][:16]}... when it was written"
        return None
    import pyarrow.parquet as pq

    try:
        f = pq.ParquetFile(part)
        for i in range(f.num_row_groups):
            f.read_row_group(i)
    except Exception as e:  # noqa: BLE001 - any decode failure means the part is damaged
        return f"unreadable: {type(e).__name__}: {e}"[:500]
    return None
