"""Refit the shipped geometric scorer model (``datagen/scoring/geometric_default.json``).

    PYTHONPATH=. .venv/bin/python benchmarks/fit_scorer.py [--seeds 11 12 13] [--scenes 12] [--out DIR]
        [--model-out FILE] [--no-sparse]

Builds, per seed, the workspaces ``datagen demo`` builds (``synth --preset eval``: masks, box-only and
sparse depth; ``benchmarks/bench_scorer.py``'s ``workspaces_for``, reused from ``--out`` when there),
fits :func:`datagen.scoring.model.fit_model` on all of them (what ``datagen scorer fit -w ...`` does)
and writes the model with its training-data hash; ``training.workspaces`` describes the sets instead
of naming the build folder. Rebuilt from scratch, seeds 11-13 give data hash ``aa7ed4925259...`` (the
shipped model); ``--no-sparse`` gives ``775fcb03a760...`` (the model before the sparse sets were added).
Evaluate with ``bench_scorer.py --model FILE`` on seeds never fitted (21 22 23).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench_scorer import SPARSE, VARIANTS, workspaces_for

from datagen.scoring.model import DEFAULT_MODEL_PATH, fit_model, training_set


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--out", type=Path, default=None, help="keep (and reuse) the workspaces here")
    ap.add_argument("--model-out", type=Path, default=DEFAULT_MODEL_PATH)
    ap.add_argument("--no-sparse", action="store_true", help="masks and box-only workspaces only")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="fit_scorer_"))
    names = [n for n, _, _ in VARIANTS] + ([] if a.no_sparse else [SPARSE[0]])
    wss, desc = [], []
    for s in a.seeds:
        got = workspaces_for(s, a.scenes, out, sparse=not a.no_sparse)
        for n in names:
            wss.append(got[n])
            desc.append(f"synth --preset eval, {a.scenes} scenes, seed {s}, {n} "
                        "(datagen.demo.build_workspace, DEMO_OVERRIDES)")
    model = fit_model(training_set(wss), seeds=list(a.seeds))
    model.training["workspaces"] = desc
    model.save(a.model_out)
    tr = model.training
    print(f"{model.name}: {tr['n_candidates']} candidates of {tr['n_annotations']} annotations, data hash "
          f"{tr['data_hash']}; wrote {a.model_out}")


if __name__ == "__main__":
    main()
