"""Exit codes of the `datagen` commands and what a run or an ingest says on the way out.

| code | meaning |
|---|---|
| 0 | success: row-level errors are allowed (counted in the summary); a stage with nothing to do is fine |
| 1 | a shard failed, or a stage (or an ingest) wrote 0 rows and recorded errors: it produced nothing but errors |
| 2 | usage or configuration error (bad option, unknown stage, invalid `--set`, not a workspace) |
| 3 | the workspace is busy: another process holds its lock (`datagen.lock`); `--wait` waits instead |

:func:`run_outcome` and :func:`ingest_outcome` turn a finished ``RunReport`` / ``IngestReport``
into (code, lines); on code 1 the lines name the top error kinds with their counts, an example
message and the fix (``FIX_HINTS``). The CLI only prints them; a notebook can call them too.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from datagen.partsums import damage_hint

if TYPE_CHECKING:  # imported for types only: the CLI imports the exit codes before anything heavy
    from datagen.engine.runner import RunReport
    from datagen.ingest.report import IngestReport
    from datagen.store import Workspace

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_BUSY = 3  # another process holds the workspace lock (datagen.lock)

TOP_KINDS = 5
# Kinds that only follow from another error (listed after the causes, whatever their counts).
CONSEQUENCES = frozenset({"image_skipped"})

# Error kind -> what to do about it. Kinds without an entry get the generic query hint.
FIX_HINTS: dict[str, str] = {
    "no_depth": (
        "the geometry stage's depth backend is geometry.depth_backend = sensor, which needs a depth map per image: "
        "ingest them with `datagen ingest omni3d ANN --images DIR --depth DEPTH_DIR` (an Omni3D-format file for "
        "the same images; files are matched by image stem). Monocular depth backends (geometry.depth_backend = "
        "moge2) are not implemented yet, so photos without depth cannot be lifted"
    ),
    "missing_image_file": (
        "--images must be the folder the file's `file_name` (COCO) / `file_path` (Omni3D) entries are relative "
        "to; compare the path in the message with where the images are (and that they are readable), then ingest "
        "again"
    ),
    "image_path_outside_root": (
        "the file's image names must be relative paths inside --images (no absolute paths, no `..` out of it); "
        "pass the folder that holds them all as --images"
    ),
    "image_skipped": "the annotation's image was skipped: fix that image's error (listed with it) and ingest again",
    "undecodable_image": "the image file is not a readable image (truncated download?); replace it and ingest again",
    "unknown_image": "annotations name image ids the file does not list: the file is incomplete or the wrong one",
    "unknown_category": "annotations name category ids the file does not list: the file is incomplete or the wrong one",
    "malformed_annotation": "annotation records lack id, image_id or a box: the file is not in the expected format",
    "malformed_image": "image records lack id, file name, width or height: the file is not in the expected format",
    "invalid_bbox": "boxes must be 4 finite numbers: [x, y, w, h] (COCO) or [x1, y1, x2, y2] (Omni3D), in pixels",
    "bbox_outside_image": (
        "boxes lie outside their image: check that width/height in the file match the image files and that "
        "boxes are COCO [x, y, w, h] in pixels"
    ),
    "zero_area_bbox": "boxes with zero width or height cannot be lifted; they are skipped",
    "undecodable_depth": "depth maps must be uint16 PNG (with --depth-scale), .npz in mm (key 'depth') or .npy in m",
    "no_valid_depth": "the depth map has no positive finite value: check the file and --depth-scale",
    "negative_depth": "depth maps must hold distances >= 0: check the file's encoding and --depth-scale",
    "too_few_points": (
        "too few depth points fall inside the object's box or mask: check that the depth maps align with the "
        "images and their scale (--depth-scale at ingest)"
    ),
}


@dataclass
class ErrorKind:
    """How many errors rows of one (stage, kind), with one example message."""

    stage: str
    kind: str
    count: int
    example: str = ""


@dataclass
class Outcome:
    """The exit code and the lines to print (to stderr when the code is not 0)."""

    code: int
    lines: list[str] = field(default_factory=list)


def fix_for(kind: str, stage: str) -> str:
    return FIX_HINTS.get(kind) or (
        f"see every message: datagen sql \"SELECT key, message FROM errors WHERE stage = '{stage}' "
        f"AND kind = '{kind}'\"")


def error_kinds(ws: Workspace, stages: list[str], limit: int = TOP_KINDS) -> list[ErrorKind]:
    """The most frequent error kinds of the named stages in the ``errors`` table, most frequent first."""
    if not stages:
        return []
    rows = ws.query(
        "SELECT stage, kind, count(*) AS n, min(message) AS example FROM errors WHERE list_contains(?, stage) "
        "GROUP BY stage, kind ORDER BY n DESC, stage, kind", [stages]).to_pylist()
    per_stage: Counter[str] = Counter()
    out = []
    for r in sorted(rows, key=lambda r: r["kind"] in CONSEQUENCES):  # stable: counts order within each group
        if per_stage[r["stage"]] < limit:
            per_stage[r["stage"]] += 1
            out.append(ErrorKind(r["stage"], r["kind"], int(r["n"]), r["example"] or ""))
    return out


def _kind_lines(kinds: list[ErrorKind]) -> list[str]:
    lines = []
    for k in kinds:
        lines.append(f"  {k.kind}: {k.count} (e.g. {k.example})")
        lines.append(f"    fix: {fix_for(k.kind, k.stage)}")
    return lines


def empty_stages(report: RunReport) -> list[str]:
    """Stages that ran, wrote no row and recorded errors: every item they had failed."""
    return [s.stage for s in report.stages if s.shards_run > 0 and s.rows == 0 and s.errors > 0]


def run_outcome(report: RunReport, errors: list[ErrorKind]) -> Outcome:
    """Exit code and closing lines of a run. ``errors``: the error kinds of the run's stages
    (:func:`error_kinds` of ``empty_stages(report)``)."""
    lines: list[str] = []
    code = EXIT_OK
    if not report.ok:
        code = EXIT_FAILED
        for s in report.stages:
            lines += [f"failed {f}" for f in s.failures[:20]]
        hints = [h for s in report.stages for f in s.failures if (h := damage_hint(f))]
        if hints:  # rerunning alone would fail on the same damaged part again
            lines.append("some shards failed" + hints[0] + "; then rerun the same command")
        else:
            lines.append("some shards failed; rerun the same command to redo exactly those")
    for name in empty_stages(report):
        code = EXIT_FAILED
        s = next(s for s in report.stages if s.stage == name)
        lines.append(f"{name} wrote 0 rows and recorded {s.errors} errors; top error kinds:")
        lines += _kind_lines([k for k in errors if k.stage == name])
    return Outcome(code, lines)


def ingest_outcome(report: IngestReport) -> Outcome:
    """Exit code and closing lines of an ingest: 1 when the file had images (or annotations) and none
    of them is in the workspace now (all were refused), 0 otherwise (refused rows are counted)."""
    empty = [what for what, seen, kept in (
        ("images", report.images_in_file, report.images_resolved),
        ("annotations", report.annotations_in_file, report.annotations_resolved),
    ) if seen > 0 and kept == 0]
    if not empty or not report.rows_skipped:
        return Outcome(EXIT_OK)
    lines = [f"{report.file}: ingested none of its "
             + " and none of its ".join(f"{getattr(report, f'{w}_in_file')} {w}" for w in empty)
             + f"; {report.rows_skipped} rows refused; top error kinds"
             + (f" (of the first {len(report.errors)}):" if len(report.errors) < report.rows_skipped else ":")]
    counts = Counter(e.kind for e in report.errors)
    examples = {}
    for e in report.errors:
        examples.setdefault(e.kind, e.message)
    ranked = sorted(counts.items(), key=lambda kn: (kn[0] in CONSEQUENCES, -kn[1], kn[0]))
    kinds = [ErrorKind("ingest", k, n, examples[k]) for k, n in ranked[:TOP_KINDS]]
    lines += _kind_lines(kinds)
    return Outcome(EXIT_FAILED, lines)
