"""`datagen eval candidates`: candidate quality against ground-truth boxes (omni3d ingest, synth).

Per generator and step (raw, translated, rotated): median and mean 3D IoU, share with IoU >= 0.25
and >= 0.5, centre error relative to GT depth, per-axis relative size error, canonical yaw error,
and the best-of-candidates oracle (max IoU over the real generators of an object), and the same
over the candidates the ``cap`` stage kept (at most five per object: the oracle a perfect choice
among the five shown reaches); also per category. Every generator in the tables is reported,
imported ones too. ``max_visibility`` restricts it to partly visible objects (GT visibility below
it). Everything is computed over whole columns (exact oriented 3D IoU, vectorised).

With ``min_returns`` (sparse LiDAR maps): the objects whose GT box holds at least that many depth
returns (Omni3D's ``lidar_pts``: measured points inside the 3D box, here grown by
RETURNS_GROW_M for the sensor's noise), how many of them got candidates, and the best-of oracle
over all of them (an object without candidates counts as IoU 0).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datagen.geometry.boxes import canonicalize, yaw_of
from datagen.geometry.camera import backproject_depth, scale_boxes_xyxy
from datagen.geometry.iou import iou_3d
from datagen.models.registry import evaluation_only_generators
from datagen.store import Workspace

EVAL_SQL = """
SELECT c.candidate_id, c.annotation_id, c.generator, c.step, o.category_id,
       c.center_cam, c.dimensions, c.R_cam,
       o.gt_box3d.center_cam AS gt_center, o.gt_box3d.dimensions AS gt_dims, o.gt_box3d.R_cam AS gt_R,
       (o.mask_rle IS NOT NULL) AS has_mask, o.gt_box3d.visibility AS visibility,
       (c.candidate_id IN (SELECT candidate_id FROM filter_results
                           WHERE filter = 'candidate_cap' AND NOT passed)) AS capped
FROM candidates c JOIN objects o USING (annotation_id)
WHERE o.gt_box3d IS NOT NULL
"""

STEPS = ("raw", "translated", "rotated")
# Returns within this distance (m) outside a GT box still count as its own (range noise, mm rounding).
RETURNS_GROW_M = 0.05

RETURNS_SQL = """
SELECT o.annotation_id, o.bbox_xyxy, o.gt_box3d.center_cam AS gt_center, o.gt_box3d.dimensions AS gt_dims,
       o.gt_box3d.R_cam AS gt_R, i.width, i.height, g.depth_artifact, g.K_px, g.working_width, g.working_height
FROM objects o JOIN geometry g USING (image_id) JOIN images i USING (image_id)
WHERE o.gt_box3d IS NOT NULL
ORDER BY g.depth_artifact
"""


def returns_in_gt_boxes(ws: Workspace) -> dict[str, int]:
    """annotation_id -> the number of valid depth pixels inside its 2D box (at the working
    resolution) whose back-projected point lies inside its GT 3D box grown by RETURNS_GROW_M, for
    every object with a GT box and a geometry row. One depth artifact read per image."""
    t = ws.query(RETURNS_SQL)
    out: dict[str, int] = {}
    if t.num_rows == 0:
        return out
    rows = t.to_pylist()
    depth, current = None, None
    for r in rows:
        if r["depth_artifact"] != current:
            current = r["depth_artifact"]
            depth = np.load(ws.abspath(current))
        H, W = depth.shape
        K = np.asarray(r["K_px"], dtype=np.float64)
        b = scale_boxes_xyxy(np.asarray(r["bbox_xyxy"], dtype=np.float64), r["working_width"] / r["width"],
                             r["working_height"] / r["height"])
        x0, y0 = int(np.clip(np.ceil(b[0]), 0, W)), int(np.clip(np.ceil(b[1]), 0, H))
        x1, y1 = int(np.clip(np.floor(b[2]) + 1, 0, W)), int(np.clip(np.floor(b[3]) + 1, 0, H))
        Kc = K.copy()
        Kc[0, 2] -= x0
        Kc[1, 2] -= y0
        P, _ = backproject_depth(depth[y0:y1, x0:x1], Kc) if x1 > x0 and y1 > y0 else (np.zeros((0, 3)), None)
        R = np.asarray(r["gt_R"], dtype=np.float64).reshape(3, 3)
        half = np.asarray(r["gt_dims"], dtype=np.float64)[[2, 1, 0]] / 2 + RETURNS_GROW_M  # local x: L, y: H, z: W
        local = (P - np.asarray(r["gt_center"], dtype=np.float64)) @ R
        out[r["annotation_id"]] = int(np.all(np.abs(local) <= half, axis=1).sum())
    return out


def _np(col: pa.ChunkedArray, shape: tuple[int, ...]) -> np.ndarray:
    arr = col.combine_chunks()
    while isinstance(arr.type, pa.FixedSizeListType | pa.ListType):
        arr = arr.flatten()
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64).reshape((len(col), *shape))


def candidate_errors(t: pa.Table) -> dict[str, np.ndarray]:
    """Per-candidate IoU and errors for a table of candidates with their GT (EVAL_SQL columns)."""
    c, d, R = _np(t["center_cam"], (3,)), _np(t["dimensions"], (3,)), _np(t["R_cam"], (3, 3))
    gc, gd, gR = _np(t["gt_center"], (3,)), _np(t["gt_dims"], (3,)), _np(t["gt_R"], (3, 3))
    iou = iou_3d(c, d, R, gc, gd, gR)
    depth = np.maximum(np.abs(gc[:, 2]), 1e-6)
    center_rel = np.linalg.norm(c - gc, axis=1) / depth
    cd, cR = canonicalize(d, R)
    gcd, gcR = canonicalize(gd, gR)
    size_err = np.mean(np.abs(cd - gcd) / np.maximum(gcd, 1e-6), axis=1)
    dyaw = np.abs(yaw_of(cR) - yaw_of(gcR)) % np.pi
    yaw_err = np.degrees(np.minimum(dyaw, np.pi - dyaw))
    return {"iou": iou, "center_err_rel": center_rel, "size_err": size_err, "yaw_err_deg": yaw_err}


def _summary(iou: np.ndarray, extra: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "n": int(iou.size),
        "median_iou": float(np.median(iou)) if iou.size else None,
        "mean_iou": float(np.mean(iou)) if iou.size else None,
        "acc25": float(np.mean(iou >= 0.25)) if iou.size else None,
        "acc50": float(np.mean(iou >= 0.5)) if iou.size else None,
    }
    for k, v in (extra or {}).items():
        out[k] = float(np.median(v)) if v.size else None
    return out


def _best_of(iou: np.ndarray, ann: np.ndarray) -> dict[str, Any]:
    """Max IoU per annotation (the oracle a perfect selector reaches), summarised."""
    order = np.lexsort((-iou, ann))
    a_sorted = ann[order]
    first = np.r_[True, a_sorted[1:] != a_sorted[:-1]]
    return _summary(iou[order][first])


def evaluate_candidates(ws: Workspace, evaluation_only: frozenset[str] | None = None,
                        masks: str = "all", min_returns: int | None = None,
                        max_visibility: float | None = None) -> dict[str, Any]:
    """The JSON report of `datagen eval candidates`. ``masks``: all | with_mask | box_only;
    ``evaluation_only``: the reference generators (default: the registered evaluation-only ones);
    ``min_returns``: add ``returns`` (see the module docstring); ``max_visibility``: only objects
    whose GT visibility is known and below it."""
    if evaluation_only is None:
        evaluation_only = evaluation_only_generators()
    t = ws.query(EVAL_SQL)
    if masks != "all":
        want = masks == "with_mask"
        t = t.filter(pc.equal(t["has_mask"], want))
    if max_visibility is not None:
        t = t.filter(pc.fill_null(pc.less(t["visibility"], max_visibility), False))
    if t.num_rows == 0:
        return {"by_generator": [], "best_of": {}, "best_of_five": {}, "by_category": [], "n_objects": 0}
    err = candidate_errors(t)
    gen = np.asarray(t["generator"].to_pylist(), dtype=object)
    step = np.asarray(t["step"].to_pylist(), dtype=object)
    cat = np.asarray(t["category_id"].to_pylist(), dtype=object)
    ann = np.asarray(t["annotation_id"].to_pylist(), dtype=object)
    by_gen = []
    for g in sorted(set(gen)):
        for s in STEPS:
            m = (gen == g) & (step == s)
            if m.any():
                extra = {k: err[k][m] for k in ("center_err_rel", "size_err", "yaw_err_deg")}
                by_gen.append({"generator": g, "step": s, **_summary(err["iou"][m], extra)})
    best_of: dict[str, Any] = {}
    best_of_five: dict[str, Any] = {}
    real = ~np.isin(gen, list(evaluation_only))
    kept = real & ~np.asarray(t["capped"].to_pylist(), dtype=bool)
    for s in STEPS:
        m = real & (step == s)
        if m.any():
            best_of[s] = _best_of(err["iou"][m], ann[m])
        k = kept & (step == s)
        if k.any():
            best_of_five[s] = _best_of(err["iou"][k], ann[k])
    by_cat = []
    final = step == "rotated"
    for g in sorted(set(gen[final])):
        for k in sorted(set(cat[final & (gen == g)])):
            m = final & (gen == g) & (cat == k)
            by_cat.append({"category": k, "generator": g, "step": "rotated", **_summary(err["iou"][m])})
    report = {"by_generator": by_gen, "best_of": best_of, "best_of_five": best_of_five, "by_category": by_cat,
              "n_objects": int(len(set(ann)))}
    if min_returns is not None:
        report["returns"] = _returns_report(ws, min_returns, ann, step, real, err["iou"], masks)
    return report


def _returns_report(ws: Workspace, min_returns: int, ann: np.ndarray, step: np.ndarray, real: np.ndarray,
                    iou: np.ndarray, masks: str) -> dict[str, Any]:
    """Objects with >= min_returns returns in their GT box: how many, how many with candidates, and
    the best-of oracle per step over all of them (IoU 0 without a candidate)."""
    counts = returns_in_gt_boxes(ws)
    if masks != "all":
        has_mask = {r["annotation_id"]: r["m"] for r in ws.query(
            "SELECT annotation_id, mask_rle IS NOT NULL AS m FROM objects WHERE gt_box3d IS NOT NULL").to_pylist()}
        counts = {a: n for a, n in counts.items() if has_mask.get(a) == (masks == "with_mask")}
    chosen = sorted(a for a, n in counts.items() if n >= min_returns)
    with_cand = set(ann[real].tolist())
    best: dict[str, Any] = {}
    for s in STEPS:
        m = real & (step == s)
        top: dict[str, float] = {}
        for a, v in zip(ann[m].tolist(), iou[m].tolist(), strict=True):
            top[a] = max(top.get(a, 0.0), v)
        if top:
            best[s] = _summary(np.array([top.get(a, 0.0) for a in chosen], dtype=np.float64))
    return {"min_returns": int(min_returns), "n_objects": len(chosen),
            "with_candidates": int(sum(a in with_cand for a in chosen)),
            "without_candidates": [a for a in chosen if a not in with_cand], "best_of": best}
