"""`datagen demo`: synthetic scenes -> ingest -> every stage -> a summary table.

The embedded default needs no data and no models: scenes come from `datagen synth --preset eval`,
depth is the synthetic sensor's, and every stage runs its CPU path.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table

from datagen.engine import pipeline_order, run_stages
from datagen.store import Workspace


def run_demo(directory: Path, scenes: int = 6, seed: int = 0, workers: int | None = None,
             console: Console | None = None) -> int:
    """Build (or resume) a demo workspace in ``directory``; returns the exit code."""
    from datagen.ingest import ingest_coco, ingest_omni3d
    from datagen.synth import generate_scenes

    console = console or Console()
    directory = Path(directory)
    synth_dir = directory / "synth"
    if not (synth_dir / "omni3d.json").exists():
        console.rule("synthesizing scenes")
        summary = generate_scenes(synth_dir, scenes, seed, preset="eval")
        console.print({k: summary[k] for k in summary if k in ("images", "objects", "preset", "categories")})
    ws = Workspace.init(directory / "ws")
    console.rule("ingest")
    r1 = ingest_coco(ws, synth_dir / "coco.json", synth_dir, source="synth")
    r2 = ingest_omni3d(ws, synth_dir / "omni3d.json", synth_dir, depth_dir=synth_dir / "depth")
    console.print(f"coco.json: +{r1.images_added} images, +{r1.annotations_added} annotations; "
                  f"omni3d.json: +{r2.annotations_added} annotations ({r2.annotations_linked} linked to the 2D ones)")
    console.rule("stages")
    report = run_stages(ws, pipeline_order(), workers=workers, progress=True)
    print_summary(ws, report, console)
    return 0 if report.ok else 1


def print_summary(ws: Workspace, report, console: Console) -> None:
    counts = ws.query(
        "SELECT (SELECT count(*) FROM images) AS images, (SELECT count(*) FROM annotations) AS annotations,"
        " (SELECT count(*) FROM objects) AS objects, (SELECT count(*) FROM categories) AS categories,"
        " (SELECT count(*) FROM errors) AS errors"
    ).to_pylist()[0]
    t = Table(title=f"datagen demo — workspace {ws.root}")
    t.add_column("stage")
    t.add_column("shards run / skipped / failed", justify="right")
    t.add_column("rows", justify="right")
    t.add_column("errors", justify="right")
    t.add_column("seconds", justify="right")
    for s in report.stages:
        t.add_row(s.stage, f"{s.shards_run} / {s.shards_skipped} / {s.shards_failed}", str(s.rows), str(s.errors),
                  f"{s.seconds:.1f}")
    console.print(t)
    console.print("  ".join(f"{k}: {v}" for k, v in counts.items()))
    for s in report.stages:
        for line in s.summary.get("lines", []):
            console.print(f"  {s.stage}: {line}")
