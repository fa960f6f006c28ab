"""The geometric scorer on held-out synthetic seeds, beside the policy selection.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_scorer.py [--seeds 21 22 23] [--scenes 12] [--out DIR]
        [--model FILE] [--json FILE] [--sparse]

For each seed: ``synth --preset eval`` scenes, two workspaces built as ``datagen demo`` builds them
(masks, and box-only: masks withheld), every stage run (``datagen.demo.build_workspace``; an
existing workspace in ``--out`` is reused). The scored candidates (survivors of every filter and the
cap, real generators; what ``vlm_score`` scores) are scored with the model (default: the shipped one,
fitted on seeds 11-13, never on these) and measured against the GT boxes
(:func:`datagen.scoring.score.evaluate_scorer`):

- AUC of the total for "3D IoU >= 0.5" (and of the expected total, the model's unrounded sum);
- Spearman's rho between total and IoU;
- the share of annotations selected (best total > 10, ``vlm_select``'s rule) and the median IoU of the
  selected boxes, beside the policy selection (``select``'s query) on the same annotations;
- the rejection rate (IoU < 0.25) per total bin (< 7, 7, 8, 9, 10, 11): the paper's validation view
  (71.9% at < 7 falling to 9.2% at 11).

Prints the pooled figures (masks + box-only), then per variant and per seed; ``--sparse`` adds the
demo's sparse-depth workspace per seed, reported on its own.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from datagen.demo import DEMO_OVERRIDES, build_workspace
from datagen.scoring.model import GeometricModel
from datagen.scoring.score import evaluate_scorer
from datagen.store import Workspace
from datagen.synth import generate_scenes

VARIANTS = (("masks", "ws", False), ("box-only", "ws-boxonly", True))
SPARSE = ("sparse depth", "ws-sparse", False)  # --sparse: the demo's third workspace (LiDAR-like depth, masks)


def workspaces_for(seed: int, scenes: int, out: Path, sparse: bool = False) -> dict[str, Workspace]:
    root = out / f"seed{seed}"
    got = {}
    for name, sub, no_masks in VARIANTS + ((SPARSE,) if sparse else ()):
        synth = root / ("synth-sparse" if name == SPARSE[0] else "synth")
        if not (synth / "omni3d.json").exists():
            generate_scenes(synth, scenes, seed, sparse_depth=name == SPARSE[0], preset="eval")
        if (root / sub / "catalog.duckdb").exists():
            got[name] = Workspace.open(root / sub)
        else:
            got[name], report = build_workspace(root / sub, synth, no_masks=no_masks,
                                                overrides=DEMO_OVERRIDES, workers=1)
            if not report.ok:
                raise SystemExit(f"seed {seed} {name}: the pipeline failed")
    return got


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def print_report(title: str, r: dict) -> None:
    g, p = r["selection"]["geometric"], r["selection"]["policy"]
    print(f"== {title}: {r['n_candidates']} scored candidates of {r['n_annotations']} annotations "
          f"(IoU >= 0.5: {_pct(r['share_iou50'])})")
    print(f"  AUC(total, IoU>=0.5) {_f(r['auc_iou50'])}   AUC(expected total) {_f(r['auc_iou50_expected'])}   "
          f"Spearman rho(total, IoU) {_f(r['spearman'])}   (expected total {_f(r['spearman_expected'])})")
    print(f"  selected: geometric (total > 10) {g['selected']} = {_pct(g['share'])}, median IoU "
          f"{_f(g['median_iou'])}   |   policy {p['selected']} = {_pct(p['share'])}, median IoU {_f(p['median_iou'])}")
    bins = r["rejection_by_bin"]
    print("  rejection (IoU < 0.25) by total: " + "   ".join(
        f"{b}: {_pct(v['rejection'])} (n={v['n']})" for b, v in bins.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[21, 22, 23])
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--out", type=Path, default=None, help="keep (and reuse) the workspaces here")
    ap.add_argument("--model", type=Path, default=None, help="model file (default: the shipped one)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--sparse", action="store_true",
                    help="also the sparse-depth workspace per seed, reported on its own (not in the pooled figures)")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="bench_scorer_"))
    model = GeometricModel.load(a.model)
    held = set(model.training.get("synth_seeds", [])) & set(a.seeds)
    if held:
        print(f"warning: seeds {sorted(held)} were used to fit this model (not held out)")
    per = {s: workspaces_for(s, a.scenes, out, a.sparse) for s in a.seeds}
    print(f"model {model.name} (fitted on synth seeds {model.training.get('synth_seeds')}, "
          f"{model.training.get('n_candidates')} candidates); held-out seeds {a.seeds}, {a.scenes} scenes each")
    pooled = [d[name] for d in per.values() for name, _, _ in VARIANTS]
    results = {"pooled": evaluate_scorer(pooled, model)}
    print_report("pooled (all seeds, masks + box-only)", results["pooled"])
    for name, _, _ in VARIANTS:
        results[name] = evaluate_scorer([d[name] for d in per.values()], model)
        print_report(f"{name} (all seeds)", results[name])
    if a.sparse:
        results["sparse"] = evaluate_scorer([d[SPARSE[0]] for d in per.values()], model)
        print_report("sparse depth (all seeds; not pooled)", results["sparse"])
    for s, d in per.items():
        results[f"seed{s}"] = evaluate_scorer([d[name] for name, _, _ in VARIANTS], model)
        print_report(f"seed {s} (masks + box-only)", results[f"seed{s}"])
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
