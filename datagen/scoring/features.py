"""Per-candidate features of the geometric scorer: what the pipeline measured about each final box.

Frames and units: camera frame (x right, y down, z forward), metres; boxes (W, H, L) with ``R_cam``
columns the local axes (local x spans L, y spans H, z spans W); 2D boxes XYXY pixels at the working
resolution. Every feature is a float per candidate; a measurement a candidate lacks (a diagnostic of
another generator, a category without a prior) is a documented neutral value plus, where it
matters, a ``has_*`` indicator, so the model never sees NaN.

Groups (names in :data:`FEATURES`):
- 2D fit: ``iou2d`` and ``giou2d`` of the projected box (clipped to the image) with the annotation's
  2D box (:func:`datagen.geometry.iou.giou_2d`), ``log_proj_ratio`` the worst projected/2D side
  ratio (the ``projection_ratio`` rule's value), ``edge_contact`` (the rule's value).
- translation (depth agreement): the translate step's terms ``l_in``, ``l_tight``, ``l2d`` and the
  final ``loss`` (log), the share of the object's points inside the box (``inside_share``), the gap
  between the box's nearest corner depth and the points' 5th depth percentile and between the box
  centre and the points' median depth, both relative to depth (``near_gap_rel``, ``mid_gap_rel``).
- scale: the box's sorted axes against the category prior (``prior_pos_*``: log position in the
  range, 0 at its geometric middle, +-1 at its ends), the ``size_absolute`` rule's deviation factor,
  the points' extent over the box's along each local axis (``extent_*``).
- shape: ``footprint_cover`` (share of an 8 x 8 grid over the box's footprint holding points),
  ``fill_cells`` (share of a 6 x 6 x 6 grid holding points), ``log_points_per_m3``, the
  ``size_depth_width`` rule's value, the box's aspect ratios (``log_h_over_l``, ``log_w_over_l``).
- rotation: ``pca_yaw_off_deg`` (angle between the points' footprint principal axis and the box's
  long axis, folded to [0, 90]), ``footprint_anisotropy`` (ratio of the footprint's principal
  spreads: a round footprint has no yaw to agree with), ``rotate_yaw_delta_deg``.
- tilt: ``tilt_deg``, the angle between the box's up axis (local y) and gravity.
- context: ``log_depth``, ``log_n_points``, ``occlusion_ratio``, ``log_area2d`` (2D box share of the
  image), and one indicator per generator the model was fitted with (``gen=<name>``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from datagen.filters.rules import fixed_list_to_numpy
from datagen.geometry.camera import project_boxes, scale_boxes_xyxy
from datagen.geometry.iou import giou_2d, iou_2d
from datagen.lifting.points_artifact import load_object_points
from datagen.priors import effective_priors
from datagen.store import Workspace

BASE_FEATURES = (
    "iou2d", "giou2d", "log_proj_ratio", "edge_contact",
    "l_in", "l_tight", "l2d", "log_loss", "inside_share", "near_gap_rel", "mid_gap_rel",
    "prior_pos_s", "prior_pos_m", "prior_pos_l", "has_prior", "size_dev", "extent_x", "extent_y", "extent_z",
    "footprint_cover", "fill_cells", "log_points_per_m3", "size_depth_width", "log_h_over_l", "log_w_over_l",
    "pca_yaw_off_deg", "footprint_anisotropy", "rotate_yaw_delta_deg",
    "tilt_deg",
    "log_depth", "log_n_points", "occlusion_ratio", "log_area2d",
)
FEATURES = BASE_FEATURES  # plus "gen=<name>" indicators chosen at fit time

CANDIDATE_SQL = """
WITH fr AS (
  SELECT candidate_id,
         max(value) FILTER (WHERE filter = 'projection_ratio') AS proj_ratio,
         max(value) FILTER (WHERE filter = 'edge_contact') AS edge_contact,
         max(value) FILTER (WHERE filter = 'size_absolute') AS size_dev,
         max(value) FILTER (WHERE filter = 'size_depth_width') AS size_depth_width
  FROM filter_results WHERE candidate_id IS NOT NULL GROUP BY candidate_id)
SELECT c.candidate_id, c.annotation_id, c.image_id, c.generator, o.category_id,
       c.center_cam, c.dimensions, c.R_cam, c.n_points, c.occlusion_ratio, c.loss, c.iou2d,
       c.diagnostics['translate_l_in'] AS l_in, c.diagnostics['translate_l_tight'] AS l_tight,
       c.diagnostics['translate_l2d'] AS l2d, c.diagnostics['rotate_yaw_delta_deg'] AS rotate_yaw_delta_deg,
       o.bbox_xyxy, i.width, i.height, g.K_px, g.working_width, g.working_height, g.gravity_cam,
       p.points_artifact, p.points_key,
       fr.proj_ratio, fr.edge_contact, fr.size_dev, fr.size_depth_width
FROM final_candidates c
JOIN objects o USING (annotation_id)
JOIN images i ON i.image_id = c.image_id
JOIN geometry g ON g.image_id = c.image_id
LEFT JOIN object_points p ON p.annotation_id = c.annotation_id
LEFT JOIN fr USING (candidate_id)
{where}
ORDER BY c.candidate_id
"""


def _scalar(col: pa.ChunkedArray, fill: float) -> np.ndarray:
    """A numeric column (or a DuckDB map lookup, which may come back as a one-element list) as float64."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        vals = [v[0] if v else None for v in arr.to_pylist()]
        arr = pa.array(vals, type=pa.float64())
    out = np.asarray(arr.cast(pa.float64()).fill_null(fill).to_numpy(zero_copy_only=False), dtype=np.float64)
    return np.where(np.isfinite(out), out, fill)


def candidate_table(ws: Workspace, candidate_ids: list[str] | None = None) -> pa.Table:
    """The final candidates (all, or those ids) with everything the features read, ordered by id."""
    con = ws.connect()
    try:
        if candidate_ids is None:
            return con.sql(CANDIDATE_SQL.format(where="")).to_arrow_table()
        con.register("_want", pa.table({"candidate_id": pa.array(sorted(set(candidate_ids)), pa.string())}))
        return con.sql(CANDIDATE_SQL.format(where="WHERE c.candidate_id IN (SELECT candidate_id FROM _want)")
                       ).to_arrow_table()
    finally:
        con.close()


def _prior_positions(ws: Workspace, categories: list[str], dims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) log position of the sorted axes in the category's ranges (0 at the range's geometric
    middle, +-1 at its ends; 0 without a prior) and (n,) 1.0 where the category has a prior."""
    pri = effective_priors(ws).to_pylist()
    by_cat = {p["category_id"]: p for p in pri}
    s = np.sort(dims, axis=1)
    lo = np.full((len(categories), 3), np.nan)
    hi = np.full((len(categories), 3), np.nan)
    for k, cat in enumerate(categories):  # one dict lookup per candidate; the math below is vectorised
        p = by_cat.get(cat)
        if p is not None:
            lo[k] = (p["shortest_min"], p["middle_min"], p["longest_min"])
            hi[k] = (p["shortest_max"], p["middle_max"], p["longest_max"])
    has = np.all(np.isfinite(lo), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mid = 0.5 * (np.log(lo) + np.log(hi))
        half = np.maximum(0.5 * (np.log(hi) - np.log(lo)), 0.05)
        pos = (np.log(np.maximum(s, 1e-6)) - mid) / half
    pos = np.where(has[:, None], np.clip(pos, -10, 10), 0.0)
    return pos, has.astype(np.float64)


def _points_features(ws: Workspace, t: pa.Table, centre: np.ndarray, dims: np.ndarray, R: np.ndarray,
                     gravity: np.ndarray) -> dict[str, np.ndarray]:
    """Features of each candidate against its object's points (one artifact read per image; one
    numpy pass per candidate over that object's points)."""
    n = t.num_rows
    names = ("inside_share", "near_gap_rel", "mid_gap_rel", "extent_x", "extent_y", "extent_z", "footprint_cover",
             "fill_cells", "log_points_per_m3", "pca_yaw_off_deg", "footprint_anisotropy")
    out = {k: np.zeros(n) for k in names}
    out["pca_yaw_off_deg"][:] = 45.0
    out["footprint_anisotropy"][:] = 1.0
    arts = t["points_artifact"].to_pylist()
    keys = t["points_key"].to_pylist()
    anns = t["annotation_id"].to_pylist()
    rows = [{"annotation_id": a, "points_artifact": p, "points_key": k}
            for a, p, k in {(a, p, k) for a, p, k in zip(anns, arts, keys, strict=True) if p is not None}]
    pts = load_object_points(ws, rows) if rows else {}
    half = dims[:, [2, 1, 0]] / 2.0  # local x: L, y: H, z: W
    for i in range(n):
        got = pts.get(anns[i])
        if got is None or len(got[0]) < 4:
            continue
        P = got[0]
        depth = max(abs(centre[i, 2]), 1e-3)
        local = (P - centre[i]) @ R[i]
        h = np.maximum(half[i], 1e-4)
        inside = np.all(np.abs(local) <= h * 1.05 + 0.01, axis=1)
        out["inside_share"][i] = inside.mean()
        near_z = centre[i, 2] - float((np.abs(R[i][2]) * h).sum())  # the box's nearest corner's depth
        out["near_gap_rel"][i] = (np.percentile(P[:, 2], 5) - near_z) / depth
        out["mid_gap_rel"][i] = (np.median(P[:, 2]) - centre[i, 2]) / depth
        q = np.percentile(local, [2, 98], axis=0)
        ext = (q[1] - q[0]) / (2 * h)
        out["extent_x"][i], out["extent_y"][i], out["extent_z"][i] = np.clip(ext, 0, 5)
        li = local[inside]
        if len(li):
            u = np.clip(((li / h + 1) / 2 * 8).astype(int), 0, 7)
            out["footprint_cover"][i] = len(np.unique(u[:, 0] * 8 + u[:, 2])) / 64.0
            v = np.clip(((li / h + 1) / 2 * 6).astype(int), 0, 5)
            out["fill_cells"][i] = len(np.unique((v[:, 0] * 6 + v[:, 1]) * 6 + v[:, 2])) / 216.0
        vol = float(np.prod(2 * h))
        out["log_points_per_m3"][i] = np.log((inside.sum() + 1) / max(vol, 1e-6)) + 2 * np.log(depth)
        # The footprint in the plane orthogonal to gravity, in the box's own horizontal axes.
        gl = R[i].T @ gravity[i]
        a = R[i][:, 0] - gl[0] * gravity[i]  # the long axis' horizontal part
        a /= max(np.linalg.norm(a), 1e-9)
        b = np.cross(gravity[i], a)
        fp = np.stack([(P - centre[i]) @ a, (P - centre[i]) @ b], axis=1)
        fp -= fp.mean(axis=0)
        w, vecs = np.linalg.eigh(fp.T @ fp / len(fp))
        major = vecs[:, 1]
        ang = np.degrees(np.arctan2(abs(major[1]), abs(major[0])))  # 0 = along the box's long axis
        out["pca_yaw_off_deg"][i] = ang
        out["footprint_anisotropy"][i] = float(np.sqrt(max(w[0], 1e-12) / max(w[1], 1e-12)))
    return out


def compute_features(ws: Workspace, t: pa.Table) -> dict[str, np.ndarray]:
    """The :data:`BASE_FEATURES` of each row of ``t`` (:func:`candidate_table`), name -> (n,) float64."""
    n = t.num_rows
    centre = fixed_list_to_numpy(t["center_cam"], (3,)).reshape(n, 3)
    dims = fixed_list_to_numpy(t["dimensions"], (3,)).reshape(n, 3)
    R = fixed_list_to_numpy(t["R_cam"], (3, 3)).reshape(n, 3, 3)
    K = fixed_list_to_numpy(t["K_px"], (3, 3)).reshape(n, 3, 3)
    g = fixed_list_to_numpy(t["gravity_cam"], (3,)).reshape(n, 3) if n else np.zeros((0, 3))
    g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
    box = fixed_list_to_numpy(t["bbox_xyxy"], (4,)).reshape(n, 4)
    w = _scalar(t["width"], 1.0)
    h = _scalar(t["height"], 1.0)
    ww = _scalar(t["working_width"], 1.0)
    wh = _scalar(t["working_height"], 1.0)
    box_w = scale_boxes_xyxy(box, ww / w, wh / h) if n else box
    f: dict[str, np.ndarray] = {}
    if n:
        proj = project_boxes(centre, dims, R, K, np.stack([ww, wh], axis=1))
        clipped = np.nan_to_num(proj.clipped_xyxy, nan=0.0)
        f["iou2d"] = iou_2d(clipped, box_w)
        f["giou2d"] = giou_2d(clipped, box_w)
    else:
        f["iou2d"] = f["giou2d"] = np.zeros(0)
    f["log_proj_ratio"] = np.abs(np.log(np.clip(_scalar(t["proj_ratio"], 1.0), 1e-3, 1e3)))
    f["edge_contact"] = _scalar(t["edge_contact"], 0.0)
    f["l_in"] = np.log1p(_scalar(t["l_in"], 0.0) * 100)
    f["l_tight"] = np.log1p(_scalar(t["l_tight"], 0.0) * 100)
    f["l2d"] = _scalar(t["l2d"], 0.0)
    f["log_loss"] = np.log(np.maximum(_scalar(t["loss"], 1.0), 1e-4))
    pos, has = _prior_positions(ws, [str(c) for c in t["category_id"].to_pylist()], dims)
    f["prior_pos_s"], f["prior_pos_m"], f["prior_pos_l"] = pos.T if n else (np.zeros(0),) * 3
    f["has_prior"] = has
    f["size_dev"] = np.log(np.clip(_scalar(t["size_dev"], 1.0), 1e-3, 1e3))
    f["size_depth_width"] = np.log(np.clip(_scalar(t["size_depth_width"], 1.0), 1e-3, 1e3))
    f["log_h_over_l"] = np.log(np.maximum(dims[:, 1], 1e-4) / np.maximum(dims.max(axis=1), 1e-4))
    f["log_w_over_l"] = np.log(np.maximum(dims[:, [0, 2]].min(axis=1), 1e-4) /
                               np.maximum(dims[:, [0, 2]].max(axis=1), 1e-4))
    f["rotate_yaw_delta_deg"] = np.abs(_scalar(t["rotate_yaw_delta_deg"], 0.0))
    up = R[:, :, 1]
    f["tilt_deg"] = np.degrees(np.arccos(np.clip(np.abs(np.sum(up * g, axis=1)), 0.0, 1.0)))
    f["log_depth"] = np.log(np.maximum(np.abs(centre[:, 2]), 1e-3))
    f["log_n_points"] = np.log1p(_scalar(t["n_points"], 0.0))
    f["occlusion_ratio"] = _scalar(t["occlusion_ratio"], 0.0)
    area = np.maximum(box[:, 2] - box[:, 0], 0) * np.maximum(box[:, 3] - box[:, 1], 0)
    f["log_area2d"] = np.log(np.maximum(area / np.maximum(w * h, 1.0), 1e-6))
    f.update(_points_features(ws, t, centre, dims, R, g))
    return {k: np.asarray(f[k], dtype=np.float64) for k in BASE_FEATURES}


def feature_matrix(feats: dict[str, np.ndarray], generators: np.ndarray, names: list[str]) -> np.ndarray:
    """(n, len(names)) matrix in the model's feature order; ``gen=<g>`` columns are indicators."""
    cols: list[np.ndarray] = []
    for name in names:
        if name.startswith("gen="):
            cols.append((generators == name[4:]).astype(np.float64))
        else:
            cols.append(feats[name])
    return np.stack(cols, axis=1) if cols else np.zeros((len(generators), 0))


def candidate_features(ws: Workspace, candidate_ids: list[str] | None = None) -> tuple[pa.Table, dict[str, Any]]:
    """The candidates (:func:`candidate_table`) and their features (:func:`compute_features`)."""
    t = candidate_table(ws, candidate_ids)
    return t, compute_features(ws, t)
