"""Stages ``depicted`` (per annotation) and ``composite`` (per image): the paper's two VLM filters.

``depicted``: the crop around each object's 2D box (margin, the box drawn in yellow) and its
category name -> ``{depicted, kind: picture|poster|reflection|screen|other|none, confidence}``. One
``filter_results`` row per annotation, passed or not: filter ``depicted``, candidate_id NULL
(annotation level), value = confidence, reason = kind; it fails when depicted with confidence >=
``depicted.min_confidence``. The paper reports ~2% of annotations caught.

``composite``: every image with objects (downscaled to ``composite.max_side``) -> ``{composite,
confidence}``; one ``filter_results`` row per annotation of the image (filter ``composite``,
annotation level, value = confidence, reason = ``vlm`` or ``seam_precheck: ...``). A composite
image's annotations are ignore3D and the image is left out of every export. The optional seam
pre-check (:mod:`datagen.vlm.seams`) answers clear cases without a call.

Both also write ``vlm_replies`` (model, prompt version, reply JSON per verdict). Without a VLM
configured (no base_url) they are recorded as skipped and write nothing.
"""

from __future__ import annotations

import json
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from datagen.config import Config
from datagen.engine.contract import TableOutcome
from datagen.prompts import load as load_prompt
from datagen.render.show import ShowError
from datagen.store import Workspace
from datagen.vlm.calls import CallReport, image_request, record_errors, run_requests, skipped
from datagen.vlm.config import NOT_CONFIGURED, CompositeConfig, DepictedConfig, endpoint
from datagen.vlm.crops import box_crop, image_rgb, iter_image_batches, whole_image
from datagen.vlm.seams import precheck
from schemas import ErrorRow, FilterResultRow, VlmReplyRow, rows_to_table

DEPICTED_PART = "depicted-table.parquet"
COMPOSITE_PART = "composite-table.parquet"


class DepictedReply(BaseModel):
    depicted: bool = Field(description="true when the outlined object is a depiction, not a real 3D instance")
    kind: Literal["picture", "poster", "reflection", "screen", "other", "none"]
    confidence: float = Field(ge=0.0, le=1.0)


class CompositeReply(BaseModel):
    composite: bool = Field(description="true when the image is made of several sub-images")
    confidence: float = Field(ge=0.0, le=1.0)


def _write(ws: Workspace, part: str, results: list[FilterResultRow], replies: list[VlmReplyRow]) -> None:
    ws.write_part("filter_results", part, rows_to_table(FilterResultRow, results))
    ws.write_part("vlm_replies", part, rows_to_table(VlmReplyRow, replies))


DEPICTED_SQL = """
SELECT o.annotation_id, o.image_id, o.category_id, o.bbox_xyxy, i.file_path, i.width, i.height
FROM objects o JOIN images i USING (image_id)
ORDER BY o.image_id, o.annotation_id
"""


def run_depicted(ws: Workspace, config: Config) -> TableOutcome:
    """The `depicted` stage's work: one filter_results row per annotation (skipped without a VLM)."""
    cfg: DepictedConfig = config["depicted"]  # type: ignore[assignment]
    parts = {"filter_results": DEPICTED_PART, "vlm_replies": DEPICTED_PART}
    ep = endpoint(config, "depicted")
    if ep is None:
        return skipped(ws, "depicted", parts, NOT_CONFIGURED)
    template, version = load_prompt(cfg.prompt)
    rows = ws.query(DEPICTED_SQL).to_pylist()
    results: list[FilterResultRow] = []
    replies: list[VlmReplyRow] = []
    bad: list[ErrorRow] = []
    total = CallReport()
    for batch in iter_image_batches(rows):
        requests, keys = [], []
        for group in batch:
            try:
                rgb = image_rgb(group[0])
            except ShowError as e:
                bad += [ErrorRow(stage="depicted", key=r["annotation_id"], kind="bad_image", message=str(e))
                        for r in group]
                continue
            for r in group:
                try:
                    crop = box_crop(rgb, r["bbox_xyxy"], cfg.margin, cfg.out_side)
                except ValueError as e:
                    bad.append(ErrorRow(stage="depicted", key=r["annotation_id"], kind="bad_box",
                                        message=f"annotation {r['annotation_id']}: {e}"))
                    continue
                requests.append(image_request(r["annotation_id"], template.replace("{category}", r["category_id"]),
                                              crop, DepictedReply))
                keys.append(r)
        res, rep = run_requests(ws, "depicted", ep, requests)
        total.add(rep)
        for r, out in zip(keys, res, strict=True):
            if not out.ok or out.value is None:
                continue
            v: DepictedReply = out.value  # type: ignore[assignment]
            fails = v.depicted and v.confidence >= cfg.min_confidence
            results.append(FilterResultRow(
                candidate_id=None, annotation_id=r["annotation_id"], image_id=r["image_id"], stage="depicted",
                filter="depicted", value=v.confidence, bound=f"not depicted, or confidence < {cfg.min_confidence}",
                passed=not fails, reason=v.kind))
            replies.append(VlmReplyRow(stage="depicted", key=r["annotation_id"], image_id=r["image_id"],
                                       model=ep.model, prompt_version=version, reply=out.content or "",
                                       cached=out.cached))
    _write(ws, DEPICTED_PART, results, replies)
    record_errors(ws, "depicted", total, bad)
    n_fail = sum(not r.passed for r in results)
    lines = [f"{len(results)} annotations checked, {n_fail} depicted ({n_fail / max(len(results), 1):.1%}); "
             + total.line()]
    return TableOutcome(rows=len(results), errors=len(total.errors) + len(bad),
                        summary={"depicted": n_fail, "lines": lines})


COMPOSITE_SQL = """
SELECT o.annotation_id, o.image_id, i.file_path, i.width, i.height
FROM objects o JOIN images i USING (image_id)
ORDER BY o.image_id, o.annotation_id
"""


def run_composite(ws: Workspace, config: Config) -> TableOutcome:
    """The `composite` stage's work: per image with objects, one filter_results row per annotation."""
    cfg: CompositeConfig = config["composite"]  # type: ignore[assignment]
    parts = {"filter_results": COMPOSITE_PART, "vlm_replies": COMPOSITE_PART}
    ep = endpoint(config, "composite")
    if ep is None:
        return skipped(ws, "composite", parts, NOT_CONFIGURED)
    prompt, version = load_prompt(cfg.prompt)
    rows = ws.query(COMPOSITE_SQL).to_pylist()
    results: list[FilterResultRow] = []
    replies: list[VlmReplyRow] = []
    bad: list[ErrorRow] = []
    total = CallReport()
    answered_by_precheck = 0
    n_images = 0
    for batch in iter_image_batches(rows):
        requests, groups = [], []
        for group in batch:
            image_id = group[0]["image_id"]
            try:
                rgb = image_rgb(group[0])
            except ShowError as e:
                bad.append(ErrorRow(stage="composite", key=image_id, kind="bad_image", message=str(e)))
                continue
            n_images += 1
            small = whole_image(rgb, cfg.max_side)
            if cfg.precheck:
                verdict, seam = precheck(small, cfg.seam_composite_min, cfg.seam_single_max)
                if verdict is not None:
                    answered_by_precheck += 1
                    why = f"seam_precheck: {seam.axis} seam at {seam.position} px spans {seam.strength:.0%}"
                    reply = json.dumps({"composite": verdict, "seam": seam.__dict__})
                    _composite_rows(results, group, verdict, float(seam.strength), cfg, why)
                    replies.append(VlmReplyRow(stage="composite", key=image_id, image_id=image_id,
                                               model="seam_precheck", prompt_version=None, reply=reply))
                    continue
            requests.append(image_request(image_id, prompt, small, CompositeReply))
            groups.append(group)
        res, rep = run_requests(ws, "composite", ep, requests)
        total.add(rep)
        for group, out in zip(groups, res, strict=True):
            if not out.ok or out.value is None:
                continue
            v: CompositeReply = out.value  # type: ignore[assignment]
            fails = v.composite and v.confidence >= cfg.min_confidence
            _composite_rows(results, group, fails, v.confidence, cfg, "vlm")
            replies.append(VlmReplyRow(stage="composite", key=group[0]["image_id"], image_id=group[0]["image_id"],
                                       model=ep.model, prompt_version=version, reply=out.content or "",
                                       cached=out.cached))
    _write(ws, COMPOSITE_PART, results, replies)
    record_errors(ws, "composite", total, bad)
    failed_images = len({r.image_id for r in results if not r.passed})
    lines = [f"{n_images} images checked, {failed_images} composite; {answered_by_precheck} answered by the seam "
             "pre-check; " + total.line()]
    return TableOutcome(rows=len(results), errors=len(total.errors) + len(bad),
                        summary={"composite_images": failed_images, "precheck": answered_by_precheck,
                                 "lines": lines})


def _composite_rows(out: list[FilterResultRow], group: list[dict], composite: bool, value: float,
                    cfg: CompositeConfig, why: str) -> None:
    for r in group:
        out.append(FilterResultRow(
            candidate_id=None, annotation_id=r["annotation_id"], image_id=r["image_id"], stage="composite",
            filter="composite", value=float(np.clip(value, 0.0, 1.0)),
            bound=f"not composite, or confidence < {cfg.min_confidence}", passed=not composite, reason=why))
