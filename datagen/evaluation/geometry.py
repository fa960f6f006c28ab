"""`datagen eval geometry`: the geometry stage's depth, intrinsics and gravity against ground truth.

Ground truth is an Omni3D-format JSON (``K`` per image, optionally our ``gravity_cam``; annotations
with ``R_cam``) and optionally a folder of GT depth maps (found by image path or stem as at ingest:
uint16 ``.png`` x ``gt_depth_scale``, ``.npz`` mm, ``.npy`` m). Workspace images are matched to GT
images as the ``import`` backend matches them (our ``datagen_id``, the resolved path, else the
longest unique trailing part of the path; GT paths are relative to ``gt_images``, default the JSON's
folder).

Per image:
- depth: AbsRel = mean |d - d*| / d* and δ1 = share with max(d / d*, d* / d) < 1.25, over the pixels
  where both have a value, at the working resolution (GT resized by nearest neighbour);
- intrinsics: focal error % = |f - f*| / f* x 100 with f = (fx + fy) / 2 at the original resolution;
- gravity: the angle (degrees) to the GT gravity, else to the GT boxes' vertical axis (the mean of
  their local y axes, R_cam[:, 1], signed down).
Summaries are per backend (``depth_backend``, ``K_source``, ``gravity_source``) and over all images.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from datagen.geometry.camera import scale_intrinsics
from datagen.models.imported import ImageIndex, ImportEntry
from datagen.store import Workspace


def _gt_entries(gt_json: Path) -> tuple[list[ImportEntry], dict[str, np.ndarray]]:
    """GT images (as import entries, keyed by their JSON id in ``origin``) and the box-axis gravity
    of each GT image id that has upright boxes."""
    data = json.loads(Path(gt_json).read_text())
    entries = []
    for im in data.get("images", []):
        K = im.get("K")
        g = im.get("gravity_cam")
        entries.append(ImportEntry(str(im["file_path"]), im.get("width"), im.get("height"),
                                   None if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3),
                                   None if g is None else np.asarray(g, dtype=np.float64), None,
                                   datagen_id=im.get("datagen_id"), origin=str(im["id"])))
    axes: dict[str, list[np.ndarray]] = {}
    for a in data.get("annotations", []):
        R = a.get("R_cam")
        if R is None or a.get("valid3D") is False:
            continue
        y = np.asarray(R, dtype=np.float64).reshape(3, 3)[:, 1]
        axes.setdefault(str(a["image_id"]), []).append(y if y[1] >= 0 else -y)
    box_g = {k: np.mean(v, axis=0) / np.linalg.norm(np.mean(v, axis=0)) for k, v in axes.items()}
    return entries, box_g


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _summary(values: list[float], thresholds: tuple[float, ...] = ()) -> dict[str, Any]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0}
    out: dict[str, Any] = {"n": int(v.size), "median": float(np.median(v)), "mean": float(v.mean()),
                           "p90": float(np.quantile(v, 0.9)), "max": float(v.max())}
    for t in thresholds:
        out[f"within_{t:g}"] = float(np.mean(v <= t))
    return out


def evaluate_geometry(ws: Workspace, gt_json: Path, gt_depth: Path | None = None, gt_images: Path | None = None,
                      gt_depth_scale: float = 0.001) -> dict[str, Any]:
    """Score every ``geometry`` row that matches a GT image. Returns ``{"images": [per image], "depth",
    "intrinsics", "gravity": {backend | "all": summary}, "matched", "unmatched": [image ids]}``; gravity
    summaries have median / mean / p90 / max degrees and the shares within 2, 5 and 10 degrees."""
    import cv2

    from datagen.ingest.depth_files import find_depth, load_depth_m

    gt_json = Path(gt_json)
    entries, box_g = _gt_entries(gt_json)
    index = ImageIndex(entries, Path(gt_images) if gt_images is not None else gt_json.parent)
    rows = ws.query("SELECT g.*, i.file_path, i.width, i.height FROM geometry g JOIN images i USING (image_id) "
                    "ORDER BY image_id").to_pylist()
    per_image, unmatched = [], []
    for r in rows:
        e = index.lookup(r["image_id"], r["file_path"])
        if e is None:
            unmatched.append(r["image_id"])
            continue
        rec: dict[str, Any] = {"image_id": r["image_id"], "gt_id": e.origin, "depth_backend": r["depth_backend"],
                               "K_source": r["K_source"], "gravity_source": r["gravity_source"]}
        K = scale_intrinsics(np.asarray(r["K_px"]), r["width"] / r["working_width"], r["height"] / r["working_height"])
        if e.K_px is not None:
            Kg = e.K_px if (e.width or r["width"]) == r["width"] else scale_intrinsics(
                e.K_px, r["width"] / e.width, r["height"] / e.height)  # type: ignore[operator]
            fg, fp = (Kg[0, 0] + Kg[1, 1]) / 2, (K[0, 0] + K[1, 1]) / 2
            rec["focal_error_pct"] = float(abs(fp - fg) / fg * 100.0)
        g = np.asarray(r["gravity_cam"])
        g_gt = e.gravity_cam if e.gravity_cam is not None else box_g.get(e.origin)
        if g_gt is not None:
            rec["gravity_error_deg"] = _angle(g, g_gt)
            rec["gravity_gt"] = "dataset" if e.gravity_cam is not None else "boxes"
        if gt_depth is not None:
            path = find_depth(Path(gt_depth), e.file_path)
            if path is not None:
                d_gt = load_depth_m(path, gt_depth_scale)
                d = np.load(ws.abspath(r["depth_artifact"]))
                if d_gt.shape != d.shape:
                    d_gt = cv2.resize(d_gt, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_NEAREST)
                both = (d > 0) & np.isfinite(d_gt) & (d_gt > 0)
                if both.any():
                    p, t = d[both].astype(np.float64), d_gt[both].astype(np.float64)
                    rec["abs_rel"] = float(np.mean(np.abs(p - t) / t))
                    rec["delta1"] = float(np.mean(np.maximum(p / t, t / p) < 1.25))
                    rec["depth_pixels"] = int(both.sum())
        per_image.append(rec)

    def grouped(key: str, metric: str, thresholds: tuple[float, ...]) -> dict[str, Any]:
        groups: dict[str, list[float]] = {"all": []}
        for rec in per_image:
            if metric in rec:
                groups["all"].append(rec[metric])
                groups.setdefault(rec[key], []).append(rec[metric])
        return {k: _summary(v, thresholds) for k, v in groups.items()}

    abs_rel, delta1 = grouped("depth_backend", "abs_rel", ()), grouped("depth_backend", "delta1", ())
    depth = {k: {"abs_rel": abs_rel[k], "delta1": delta1[k]} for k in abs_rel}
    return {
        "matched": len(per_image), "unmatched": unmatched,
        "depth": depth,
        "intrinsics": grouped("K_source", "focal_error_pct", (5.0, 10.0)),
        "gravity": grouped("gravity_source", "gravity_error_deg", (2.0, 5.0, 10.0)),
        "images": per_image,
    }
