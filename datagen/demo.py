"""`datagen demo`: synthetic scenes -> ingest -> every stage -> a summary table.

The embedded default needs no data and no models: scenes come from `datagen synth --preset eval`,
depth is the synthetic sensor's, and every stage runs its CPU path. Three workspaces are built
from the same scene layouts — with masks, box-only (masks withheld), and with LiDAR-like sparse
depth — so the summary shows candidate quality on each path against the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.table import Table

from datagen.console import make_console, print_rule
from datagen.engine.planner import pipeline_order
from datagen.engine.runner import RunReport, run_stages
from datagen.store import Workspace

VARIANTS = (("masks", "synth", False), ("box-only", "synth", True), ("sparse depth", "synth-sparse", False))
# The synth source stands in for COCO/LVIS/Objects365 in the val/test sampling; small budgets for a small demo.
# The evaluation-only baseline runs beside the real generators, so the summary measures against it.
DEMO_OVERRIDES = ["sample.source_shares={synth = 1.0}", "sample.val_images=2", "sample.test_images=2",
                  "sample.min_per_category=1",
                  'candidates.generators=["ransac_pca", "prior_fit", "mesh_complete", "tight_pca_baseline"]']


@dataclass
class VariantResult:
    name: str
    ws: Workspace
    report: RunReport
    evaluation: dict


def build_workspace(root: Path, synth_dir: Path, no_masks: bool = False, overrides: list[str] | None = None,
                    workers: int | None = None, progress: bool = False) -> tuple[Workspace, RunReport]:
    """Ingest a synth scene set (COCO 2D + Omni3D GT and depth) and run every stage on it."""
    from datagen.ingest import ingest_coco, ingest_omni3d

    ws = Workspace.init(root, overrides)
    overrides = None  # written into the workspace's datagen.toml by init
    ingest_coco(ws, synth_dir / "coco.json", synth_dir, source="synth", no_masks=no_masks)
    ingest_omni3d(ws, synth_dir / "omni3d.json", synth_dir, depth_dir=synth_dir / "depth", no_masks=no_masks)
    report = run_stages(ws, pipeline_order(ws.config()), overrides, workers=workers, progress=progress)
    return ws, report


def run_demo(directory: Path, scenes: int = 8, seed: int = 0, workers: int | None = None,
             console: Console | None = None) -> int:
    """Build (or resume) the demo workspaces in ``directory``; returns the exit code."""
    from datagen.evaluation.candidates import evaluate_candidates
    from datagen.synth import generate_scenes

    console = console or make_console()
    directory = Path(directory)
    for sub, sparse in (("synth", False), ("synth-sparse", True)):
        if not (directory / sub / "omni3d.json").exists():
            print_rule(console, f"synthesizing {scenes} scenes ({'sparse' if sparse else 'dense'} depth, preset eval)")
            s = generate_scenes(directory / sub, scenes, seed, sparse_depth=sparse, preset="eval")
            console.print(f"{s['counts']['images']} images, {s['counts']['annotations']} objects, "
                          f"{s['share_occluded']:.0%} occluded, {s['share_truncated']:.0%} truncated")
    results = []
    for name, sub, no_masks in VARIANTS:
        print_rule(console, f"workspace: {name}")
        ws, report = build_workspace(directory / f"ws-{sub}{'-boxonly' if no_masks else ''}", directory / sub,
                                     no_masks=no_masks, overrides=DEMO_OVERRIDES, workers=workers, progress=True)
        results.append(VariantResult(name, ws, report, evaluate_candidates(ws)))
    print_summary(results, console)
    print_automatic_branch(results, console)
    scores = score_selected_boxes(results[0].ws, directory / "export")
    console.print("selected boxes of the masks workspace scored against the synthetic ground truth "
                  f"(datagen eval predictions): AP3D {scores['AP3D']:.1f}  AP_dist {scores['AP_dist']:.1f}  "
                  f"ODS {scores['ODS']:.1f}  (exports in {directory / 'export'})")
    return 0 if all(r.report.ok for r in results) else 1


def score_selected_boxes(ws: Workspace, out: Path) -> dict:
    """Export the selected boxes as predictions and the ingested GT in the same ids; evaluate."""
    from datagen.evaluation import evaluate
    from datagen.export.omni3d import export_split

    for split in ("val", "test", "train_synthetic"):
        export_split(ws, split, out)
    export_split(ws, "all", out, fmt="gt", depth=False)
    export_split(ws, "all", out, fmt="predictions")
    return evaluate(out / "all_gt.json", out / "all_predictions.json")


AUTOMATIC_SQL = """
SELECT
  (SELECT count(*) FROM candidate_scores) AS scored,
  (SELECT string_agg(DISTINCT scorer, ', ') FROM candidate_scores) AS scorer,
  (SELECT count(*) FROM candidate_scores WHERE total = 11) AS total_11,
  (SELECT count(*) FROM candidate_scores WHERE total = 10) AS total_10,
  (SELECT count(*) FROM candidate_scores WHERE total < 10) AS total_below_10,
  (SELECT count(*) FROM selections_vlm) AS vlm_select_rows,
  (SELECT count(candidate_id) FROM selections_vlm) AS vlm_selected,
  (SELECT count(*) FROM selections_vlm WHERE candidate_id IS NULL) AS below_threshold,
  (SELECT count(*) FROM selections_small_upgrade) AS small_upgrades,
  (SELECT count(*) FROM annotation_status WHERE selection_method IN ('vlm', 'geometric')
                                              AND selected_candidate_id IS NOT NULL) AS exported_by_scorer,
  (SELECT count(*) FROM annotation_status WHERE selection_method = 'policy'
                                              AND selected_candidate_id IS NOT NULL) AS exported_by_policy,
  (SELECT count(*) FROM annotation_status WHERE ignore3D = 0) AS valid3d,
  (SELECT count(*) FROM annotation_status) AS annotations
"""


def automatic_branch_counts(ws: Workspace) -> dict:
    """What the automatic branch did in ``ws``: candidates scored (by which scorer, totals), the
    ``vlm_select`` rows (selected / below the threshold), small-object upgrades, and how many
    annotations export a box chosen by the scorer or by the policy fallback."""
    return ws.query(AUTOMATIC_SQL).to_pylist()[0]


def print_automatic_branch(results: list[VariantResult], console: Console) -> None:
    t = Table(title="automatic branch (vlm_score -> vlm_select -> small_upgrade; scorer = auto: geometric "
              "without a VLM)")
    cols = ("workspace", "scorer", "scored", "total 11 / 10 / <10", "selected (total > 10)", "below threshold",
            "small upgrades", "valid3D: scorer / policy / all")
    for col in cols:
        t.add_column(col, justify="left" if col in ("workspace", "scorer") else "right")
    for r in results:
        c = automatic_branch_counts(r.ws)
        t.add_row(r.name, c["scorer"] or "(skipped)", str(c["scored"]),
                  f"{c['total_11']} / {c['total_10']} / {c['total_below_10']}",
                  f"{c['vlm_selected']} of {c['vlm_select_rows']}", str(c["below_threshold"]), str(c["small_upgrades"]),
                  f"{c['exported_by_scorer']} / {c['exported_by_policy']} / {c['valid3d']} of {c['annotations']}")
    console.print(t)


def print_summary(results: list[VariantResult], console: Console) -> None:
    first = results[0]
    counts = first.ws.query(
        "SELECT (SELECT count(*) FROM images) AS images, (SELECT count(*) FROM annotations) AS annotations,"
        " (SELECT count(*) FROM objects) AS objects, (SELECT count(*) FROM categories) AS categories,"
        " (SELECT count(*) FROM errors) AS errors"
    ).to_pylist()[0]
    t = Table(title=f"datagen demo — stages ({first.name} workspace {first.ws.root})")
    for col in ("stage", "shards run / skipped / failed", "rows", "errors", "seconds"):
        t.add_column(col, justify="left" if col == "stage" else "right")
    for s in first.report.stages:
        t.add_row(s.stage, f"{s.shards_run} / {s.shards_skipped} / {s.shards_failed}", str(s.rows), str(s.errors),
                  f"{s.seconds:.1f}")
    console.print(t)
    console.print("  ".join(f"{k}: {v}" for k, v in counts.items()))
    for s in first.report.stages:
        for line in s.summary.get("lines", []):
            console.print(f"  {s.stage}: {line}")
    q = Table(title="candidate quality vs ground truth (3D IoU; refined = after translate + rotate)")
    for col in ("workspace", "generator", "step", "n", "median IoU", "IoU≥0.25", "IoU≥0.5", "yaw err°"):
        q.add_column(col, justify="left" if col in ("workspace", "generator", "step") else "right")
    for r in results:
        for row in r.evaluation["by_generator"]:
            if row["step"] not in ("raw", "rotated"):
                continue
            q.add_row(r.name, row["generator"], "refined" if row["step"] == "rotated" else "raw", str(row["n"]),
                      f"{row['median_iou']:.3f}", f"{row['acc25']:.0%}", f"{row['acc50']:.0%}",
                      f"{row['yaw_err_deg']:.1f}")
    console.print(q)
