"""The paper's geometric rule filters (stage `rules`, `datagen filter --rules`), vectorised.

Over every final candidate at once (numpy over the whole table):
- ``edge_contact``: share of the unclipped projected footprint outside the image; fails when >= 3%
  (the object is cut by the image border);
- ``occlusion``: the object's occlusion ratio; fails when > 15% (RANSAC-PCA candidates only);
- ``projection_ratio``: projected-box width and height (clipped to the image, like the 2D box)
  each divided by the 2D box's; fails when either is outside [0.5, 1.5];
- ``small_object``: the annotation's 2D box covers < 0.5% of the image (flagged; the paper filters
  these first and re-admits some later);
- ``sanity`` (ours): a box dimension that no object has, above ``sanity_max_size_m`` (1 km) or below
  ``sanity_min_size_m`` (0.1 mm), or not finite: a lifting failure (a corrupt depth value) that the
  ratio rules need not catch, since an absurd box far away projects like a plausible near one.
Each filter writes one ``filter_results`` row per candidate with the measured value, the bound and
a reason, so thresholds can be re-tuned in SQL. Nothing is deleted; ``annotation_status`` derives
ignore3D.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from pydantic import Field, model_validator

from datagen.config import Config, Section, check_order
from datagen.engine.contract import TableOutcome
from datagen.geometry.camera import project_boxes, scale_boxes_xyxy
from datagen.models.registry import GeneratorNames
from datagen.store import Workspace
from schemas import FilterResultRow, columns_to_table


class RulesConfig(Section):
    """Rule filters applied to the final candidates (paper defaults)."""

    @model_validator(mode="after")
    def _ordered(self) -> RulesConfig:
        check_order(self, "projection_ratio_min", "projection_ratio_max")
        check_order(self, "sanity_min_size_m", "sanity_max_size_m")
        return self

    edge_contact_max: float = Field(
        0.03, gt=0.0, le=1.0, description="fail when this share of the projected box is outside the image"
    )
    occlusion_max: float = Field(0.15, ge=0.0, le=1.0, description="fail RANSAC-PCA candidates occluded more than this")
    occlusion_generators: GeneratorNames = Field(["ransac_pca"], description="generators the occlusion rule applies to")
    projection_ratio_min: float = Field(
        0.5, gt=0.0, le=1.0, description="projected/2D width and height ratio lower bound"
    )
    projection_ratio_max: float = Field(1.5, ge=1.0, description="projected/2D width and height ratio upper bound")
    small_object_area: float = Field(
        0.005, ge=0.0, le=1.0, description="2D box area / image area below this: small_object"
    )
    sanity_max_size_m: float = Field(
        1000.0, gt=0, description="(ours) sanity: fail a box with a dimension above this (m); no object is this large"
    )
    sanity_min_size_m: float = Field(
        1e-4, ge=0, description="(ours) sanity: fail a box with a dimension below this (m) or one that is not finite"
    )


RULES = ("edge_contact", "occlusion", "projection_ratio", "small_object", "sanity")

RULES_SQL = """
SELECT c.candidate_id, c.annotation_id, c.image_id, c.generator, c.occlusion_ratio,
       c.center_cam, c.dimensions, c.R_cam, o.bbox_xyxy, i.width, i.height,
       g.K_px, g.working_width, g.working_height
FROM final_candidates c
JOIN objects o USING (annotation_id)
JOIN images i ON i.image_id = c.image_id
JOIN geometry g ON g.image_id = c.image_id
ORDER BY c.candidate_id
"""


def fixed_list_to_numpy(col: pa.ChunkedArray, shape: tuple[int, ...]) -> np.ndarray:
    """A (possibly nested) fixed-size-list column -> numpy (n, *shape), without Python loops."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    while isinstance(arr.type, pa.FixedSizeListType | pa.ListType):
        arr = arr.flatten()
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64).reshape((len(col), *shape))


def evaluate_rules(t: pa.Table, cfg: RulesConfig) -> dict[str, np.ndarray]:
    """Columns of filter_results for candidates table ``t`` (the RULES_SQL shape). Vectorised."""
    n = t.num_rows
    center = fixed_list_to_numpy(t["center_cam"], (3,))
    dims = fixed_list_to_numpy(t["dimensions"], (3,))
    R = fixed_list_to_numpy(t["R_cam"], (3, 3))
    K = fixed_list_to_numpy(t["K_px"], (3, 3))
    box = fixed_list_to_numpy(t["bbox_xyxy"], (4,))
    img_w = t["width"].to_numpy().astype(np.float64)
    img_h = t["height"].to_numpy().astype(np.float64)
    ww = t["working_width"].to_numpy().astype(np.float64)
    wh = t["working_height"].to_numpy().astype(np.float64)
    box_w = scale_boxes_xyxy(box, ww / img_w, wh / img_h)
    proj = project_boxes(center, dims, R, K, np.stack([ww, wh], -1))
    edge = proj.outside_fraction
    # The 2D box covers the visible (in-image) object, so it is compared with the clipped projection.
    pw = proj.clipped_xyxy[:, 2] - proj.clipped_xyxy[:, 0]
    ph = proj.clipped_xyxy[:, 3] - proj.clipped_xyxy[:, 1]
    bw = np.maximum(box_w[:, 2] - box_w[:, 0], 1e-6)
    bh = np.maximum(box_w[:, 3] - box_w[:, 1], 1e-6)
    rw, rh = pw / bw, ph / bh
    # The ratio farthest from 1 (in log space) is the one reported and checked.
    worst = np.where(np.abs(np.log(np.maximum(rw, 1e-9))) >= np.abs(np.log(np.maximum(rh, 1e-9))), rw, rh)
    ratio_ok = ((rw >= cfg.projection_ratio_min) & (rw <= cfg.projection_ratio_max)
                & (rh >= cfg.projection_ratio_min) & (rh <= cfg.projection_ratio_max) & np.isfinite(worst))
    area_share = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]) / (img_w * img_h)
    occ = t["occlusion_ratio"].to_numpy().astype(np.float64)
    gen = np.asarray(t["generator"].to_pylist(), dtype=object)
    occ_applies = np.isin(gen, cfg.occlusion_generators)

    ids = {k: np.asarray(t[k].to_pylist(), dtype=object) for k in ("candidate_id", "annotation_id", "image_id")}
    parts = []

    def add(name: str, mask: np.ndarray, value: np.ndarray, bound: str, passed: np.ndarray, why: str) -> None:
        k = int(mask.sum())
        reason = np.where(passed[mask], None, why).astype(object)
        parts.append({
            "candidate_id": ids["candidate_id"][mask], "annotation_id": ids["annotation_id"][mask],
            "image_id": ids["image_id"][mask], "stage": np.full(k, "rules", dtype=object),
            "filter": np.full(k, name, dtype=object), "value": value[mask],
            "bound": np.full(k, bound, dtype=object), "passed": passed[mask], "reason": reason,
        })

    everyone = np.ones(n, dtype=bool)
    add("edge_contact", everyone, edge, f"< {cfg.edge_contact_max}", edge < cfg.edge_contact_max,
        "projected box is cut by the image border")
    add("occlusion", occ_applies, occ, f"<= {cfg.occlusion_max}", occ <= cfg.occlusion_max,
        "object is occluded by nearer surfaces")
    add("projection_ratio", everyone, worst, f"[{cfg.projection_ratio_min}, {cfg.projection_ratio_max}]", ratio_ok,
        "projected box size disagrees with the 2D box")
    add("small_object", everyone, area_share, f">= {cfg.small_object_area}", area_share >= cfg.small_object_area,
        "2D box covers less than the minimum share of the image")
    with np.errstate(invalid="ignore"):
        lo, hi = dims.min(axis=1), dims.max(axis=1)
        size_ok = np.isfinite(dims).all(axis=1) & (lo >= cfg.sanity_min_size_m) & (hi <= cfg.sanity_max_size_m)
    # The dimension that breaks the bound is the value (NaN when one is not finite); else the largest.
    size = np.where(np.isfinite(dims).all(axis=1), np.where(lo < cfg.sanity_min_size_m, lo, hi), np.nan)
    add("sanity", everyone, size, f"[{cfg.sanity_min_size_m:g}, {cfg.sanity_max_size_m:g}] m", size_ok,
        "box size is absurd for any object")
    return {k: np.concatenate([p[k] for p in parts]) if parts else np.array([]) for k in parts[0]} if parts else {}


def run_rules(ws: Workspace, config: Config) -> TableOutcome:
    """The `rules` stage's work: write ``filter_results`` part rules-table.parquet, return counts."""
    cfg: RulesConfig = config["rules"]  # type: ignore[assignment]
    t = ws.query(RULES_SQL)
    cols = evaluate_rules(t, cfg) if t.num_rows else {}
    if not cols:
        cols = {f: [] for f in FilterResultRow.model_fields}
    table = columns_to_table(FilterResultRow, {k: list(v) if isinstance(v, np.ndarray) and v.dtype == object
                                               else v for k, v in cols.items()})
    ws.write_part("filter_results", "rules-table.parquet", table)
    failed = table.filter(pc.invert(table["passed"]))
    counts = {}
    for f in RULES:
        counts[f] = int(pc.sum(pc.equal(failed["filter"], f)).as_py() or 0)
    lines = [f"{t.num_rows} candidates; failed: " + ", ".join(f"{k} {v}" for k, v in counts.items())]
    return TableOutcome(rows=table.num_rows, summary={"failed": counts, "lines": lines})
