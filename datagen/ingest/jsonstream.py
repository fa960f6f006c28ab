"""Streaming reads of large JSON annotation files with ijson, turning parse failures into
IngestFormatError messages that say at which byte the file broke.

Each ``items(prefix)`` call is one pass over the file; ijson's C backend builds Python objects only
for the items under ``prefix`` and skips the rest in C, so memory is bounded by one item.

Python's ``json`` writes NaN, Infinity and -Infinity, which JSON does not have and ijson refuses. A
file holding such a value (found by a byte scan before the first pass) is read through a filter that
turns each of them into the JSON string "NaN" / "Infinity" / "-Infinity" (strings are left alone), so
the rest of the file is ingested and the row holding it fails its own check with a message naming it.
"""

from __future__ import annotations

import bisect
import mmap
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import ijson
from rich.progress import Progress, TaskID

from datagen.ingest.report import IngestFormatError

CHUNK = 1 << 16
# A prefix no real file has: the C backend then parses without building any Python object.
_NO_MATCH = "\x00datagen-no-match"
# The values Python's json writes beyond JSON, as they read after the filter.
NONFINITE_STRINGS = frozenset({"NaN", "Infinity", "-Infinity"})
_NONFINITE = (b"NaN", b"Infinity")
_WS = b" \t\r\n"
# The rest of a string up to its closing quote (or the end of the buffer), escapes included.
_STRING_REST = re.compile(rb'[^"\\]*(?:\\.[^"\\]*)*', re.S)
_VALUES = re.compile(rb"-?Infinity|NaN")
_LONGEST = len(b"-Infinity")


def _first_line(msg: str) -> str:
    return (msg.strip().splitlines() or [""])[0]


def _is_value_at(m: mmap.mmap, start: int, end: int) -> bool:
    """Whether the bytes [start, end) stand where a JSON value does: after ``[`` ``,`` or ``:``
    (and an optional ``-``), before ``,`` ``]`` or ``}``, whitespace aside."""
    j = start - 1
    if j >= 0 and m[j] == ord("-"):
        j -= 1
    while j >= 0 and m[j] in _WS:
        j -= 1
    k = end
    while k < len(m) and m[k] in _WS:
        k += 1
    return j >= 0 and k < len(m) and m[j] in b"[,:" and m[k] in b",]}"


def has_nonfinite_values(path: Path) -> bool:
    """Whether the file may hold a bare NaN / Infinity / -Infinity value (a byte scan at memory speed;
    an occurrence inside a string, such as an RLE ``counts`` string, only costs the slower filtered read)."""
    if os.path.getsize(path) == 0:
        return False
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
        for token in _NONFINITE:
            i = m.find(token)
            while i >= 0:
                if _is_value_at(m, i, i + len(token)):
                    return True
                i = m.find(token, i + 1)
    return False


class NonFiniteReader:
    """A binary file whose bare NaN, Infinity and -Infinity values read as JSON strings.

    Strings pass untouched. The reader tracks whether each read ends inside a string (and after a
    backslash there); a stretch with no backslash and no candidate value is passed on after counting its
    quotes (C speed), the others are scanned string by string. The last bytes out of any string are kept
    for the next read when they could start a value it completes. Each value gains two bytes (its
    quotes); ``inserted`` holds the output offsets of the added opening quotes, to map offsets back.
    """

    _OUT, _IN, _ESCAPE = 0, 1, 2

    def __init__(self, f):
        self._f = f
        self._carry = b""
        self._state = self._OUT
        self._out = 0
        self.inserted: list[int] = []

    def read(self, n: int = -1) -> bytes:
        if n == 0:  # ijson asks for 0 bytes to learn whether the file gives bytes or str
            return b""
        while True:
            data = self._f.read(n if n > 0 else CHUNK)
            out = self._rewrite(self._carry + data, final=not data)
            if out or not data:
                return out

    def _emit_values(self, pieces: list[bytes], seg: bytes, size: int) -> int:
        """Append ``seg`` (out of any string) with its values quoted; return the output size so far."""
        pos = 0
        for m in _VALUES.finditer(seg):
            pieces.append(seg[pos:m.start()])
            size += m.start() - pos
            self.inserted.append(self._out + size)
            pieces.append(b'"' + m.group() + b'"')
            size += m.end() - m.start() + 2
            pos = m.end()
        pieces.append(seg[pos:])
        return size + len(seg) - pos

    def _rewrite(self, buf: bytes, final: bool) -> bytes:
        pieces: list[bytes] = []
        pos = size = 0
        n = len(buf)
        self._carry = b""
        state = self._state
        if state == self._ESCAPE and n:
            pieces.append(buf[:1])
            pos = size = 1
            state = self._IN
        while pos < n:
            if state == self._IN:
                end = _STRING_REST.match(buf, pos).end()
                if end < n and buf[end] == 0x22:  # the closing quote
                    end += 1
                    state = self._OUT
                elif end < n:  # a backslash as the buffer's last byte: it escapes the next read's first
                    end = n
                    state = self._ESCAPE
                pieces.append(buf[pos:end])
                size += end - pos
                pos = end
                continue
            if buf.find(b"\\", pos) < 0 and buf.find(b"NaN", pos) < 0 and buf.find(b"Infinity", pos) < 0:
                # Nothing to rewrite: only the state at the end matters, and quotes cannot be escaped here.
                quotes = buf.count(b'"', pos)
                last = buf.rfind(b'"', pos) + 1 if quotes else pos
                state = self._IN if quotes % 2 else self._OUT
                end = n if state == self._IN or final else max(last, n - (_LONGEST - 1))
                pieces.append(buf[pos:end])
                size += end - pos
                self._carry = buf[end:]
                pos = n
                break
            quote = buf.find(b'"', pos)
            seg_end = quote if quote >= 0 else n
            seg = buf[pos:seg_end]
            if quote < 0 and not final:
                # The last bytes may start a value the next read completes; a whole value is never kept.
                whole = max((m.end() for m in _VALUES.finditer(seg)), default=0)
                keep_from = max(whole, len(seg) - (_LONGEST - 1))
                self._carry, seg = seg[keep_from:], seg[:keep_from]
            size = self._emit_values(pieces, seg, size)
            if quote < 0:
                break
            pieces.append(b'"')
            size += 1
            pos = quote + 1
            state = self._IN
        self._state = state
        out = b"".join(pieces)
        self._out += len(out)
        return out

    def file_offset(self, out_offset: int) -> int:
        """The offset in the file of an offset in what this reader returned."""
        return out_offset - 2 * bisect.bisect_left(self.inserted, out_offset)


def _locate_filtered(path: Path) -> tuple[int, str]:
    """locate_parse_error for a file read through NonFiniteReader: the failing chunk first, then that
    chunk byte by byte in a second pass; the offset is mapped back to the file's."""
    def chunks():
        with open(path, "rb") as f:
            reader = NonFiniteReader(f)
            while data := reader.read(CHUNK):
                yield reader, data

    coro = ijson.items_coro(ijson.sendable_list(), _NO_MATCH)
    failed_at = None
    pos = 0
    try:
        for _, data in chunks():
            coro.send(data)
            pos += len(data)
        coro.close()
    except (ijson.JSONError, UnicodeDecodeError):
        failed_at = pos
    if failed_at is None:
        return pos, "unknown parse error"
    coro = ijson.items_coro(ijson.sendable_list(), _NO_MATCH)
    pos = 0
    for reader, data in chunks():
        try:
            if pos + len(data) <= failed_at:
                coro.send(data)
                pos += len(data)
                continue
            for i in range(len(data)):
                coro.send(data[i:i + 1])
                pos += 1
        except (ijson.JSONError, UnicodeDecodeError) as e:
            return reader.file_offset(pos), _first_line(str(e))
        if pos > failed_at:
            break
    try:
        coro.close()
    except (ijson.JSONError, UnicodeDecodeError):
        pass
    return os.path.getsize(path), "the file ends before the JSON value is complete"


def locate_parse_error(path: Path, start: int = 0, nonfinite: bool = False) -> tuple[int, str]:
    """Byte offset at which the JSON parser first fails, and its message.

    Feeds the file to a non-building parser in large chunks up to ``start`` (the start of the chunk
    in which the failure was seen), then byte by byte, so the offset is exact to the byte. Only run
    after a failure, so its cost does not matter on good files. ``nonfinite``: the file is read
    through NonFiniteReader (``start`` is then not used).
    """
    if nonfinite:
        return _locate_filtered(path)
    coro = ijson.items_coro(ijson.sendable_list(), _NO_MATCH)
    pos = 0
    with open(path, "rb") as f:
        try:
            while pos < start:
                data = f.read(min(CHUNK, start - pos))
                if not data:
                    break
                coro.send(data)
                pos += len(data)
            while True:
                b = f.read(1)
                if not b:
                    coro.close()
                    return pos, "the file ends before the JSON value is complete"
                coro.send(b)
                pos += 1
        except (ijson.JSONError, UnicodeDecodeError) as e:
            return pos, _first_line(str(e))
    return pos, "unknown parse error"


class _CountingReader:
    """A binary file whose reads advance a progress task by the bytes read (ijson reads CHUNK at a time)."""

    def __init__(self, f, progress: Progress, task: TaskID):
        self._f, self._progress, self._task = f, progress, task

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self._progress.advance(self._task, len(data))
        return data


class JsonStream:
    """One JSON annotation file read in streaming passes.

    With a rich ``progress``, each pass shows as a task over the file's bytes."""

    def __init__(self, path: Path, expected: str, progress: Progress | None = None):
        self.path = Path(path)
        self.expected = expected
        self.progress = progress
        try:
            self.size = os.path.getsize(self.path)
        except OSError as e:
            raise IngestFormatError(f"{self.path}: cannot read the annotation file: {e}") from None
        self.nonfinite = has_nonfinite_values(self.path)
        self._check_top_level()

    def _reader(self, f):
        return NonFiniteReader(f) if self.nonfinite else f

    def _fail(self, tell: int) -> IngestFormatError:
        pos, why = locate_parse_error(self.path, max(0, tell - CHUNK), self.nonfinite)
        if pos >= self.size:
            return IngestFormatError(
                f"{self.path}: truncated JSON: the file ends at byte {self.size} before the JSON value is "
                f"complete ({why})"
            )
        with open(self.path, "rb") as f:
            f.seek(pos)
            here = f.read(_LONGEST)
        token = next((t for t in ("-Infinity", "Infinity", "NaN") if here.startswith(t.encode())), None)
        if token:  # one where no value can stand (the filter turns the others into strings)
            why = f"{token} at byte {pos}, where JSON allows no value ({why})"
        return IngestFormatError(f"{self.path}: not valid JSON at byte {pos} of {self.size}: {why}")

    def _check_top_level(self) -> None:
        with open(self.path, "rb") as f:
            try:
                first = next(iter(ijson.parse(self._reader(f))), None)
            except ijson.JSONError:
                raise self._fail(f.tell()) from None
        if first is None:
            raise IngestFormatError(
                f"{self.path}: empty file at byte 0; expected a {self.expected} JSON object"
            )
        _, event, _ = first
        if event != "start_map":
            kind = {"start_array": "a JSON array"}.get(event, f"a JSON {event}")
            raise IngestFormatError(
                f"{self.path}: the top-level value (byte 0) is {kind}, expected a {self.expected} JSON "
                "object with 'images', 'annotations' and 'categories'"
            )

    def items(self, prefix: str) -> Iterator[Any]:
        """Stream the items under ``prefix`` (e.g. ``"images.item"``); numbers as int/float."""
        with open(self.path, "rb") as f:
            source = f
            if self.progress is not None:
                what = prefix.split(".")[0]
                task = self.progress.add_task(f"{self.path.name}: {what}", total=self.size)
                source = _CountingReader(f, self.progress, task)
            source = self._reader(source)
            try:
                yield from ijson.items(source, prefix, use_float=True, buf_size=CHUNK)
            except (ijson.JSONError, UnicodeDecodeError):
                raise self._fail(f.tell()) from None
            if self.progress is not None:
                self.progress.update(task, completed=self.size)

    def not_an_object(self, array: str, index: int, value: Any) -> IngestFormatError:
        return IngestFormatError(
            f"{self.path}: {array}[{index}] is a JSON {type(value).__name__}, expected an object; "
            f"not a {self.expected} file"
        )
