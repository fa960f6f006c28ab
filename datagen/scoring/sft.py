"""`datagen vlm make-sft`: a fine-tuning set for a VLM candidate scorer, from a workspace with ground truth.

The paper fine-tunes its scorer (Molmo2) on "synthetically generated positive and negative candidate
pairs". Here, per object with a GT box (``objects.gt_box3d``, camera frame, metres), ``per_object``
perturbed copies of the GT box are drawn, each with a target label per criterion; the perturbation's
size is drawn inside that label's bin of :mod:`datagen.scoring.labels` (:func:`error_for_label`):

- scale: every dimension times ``exp(+-e)`` (error = e);
- shape: dimensions times ``exp(e * a)``, ``a`` a zero-mean permutation of (1, -1/2, -1/2) (error = e);
- translation: the centre moved by ``e * z_gt`` in a random direction;
- rotation: a turn of e degrees about the box's up axis (local y);
- tilt: a turn of e degrees about the box's local x axis (its up axis leans by e, its yaw is kept);
- category 0: the crop is described with another category's name (the workspace's categories).

The labels written are always those of the box written: each box's errors are measured again against
the GT (:func:`box_errors`); a draw whose measured labels differ from the target (a shape change that
swaps W and L, a turn folded by a square footprint) is redrawn, and after ``MAX_TRIES`` the measured
labels are kept. Target totals cycle over 0..11 so the set is balanced across totals (the manifest
counts them); every choice comes from a generator seeded by (seed, annotation id, index): the same
workspace and seed give the same files, byte for byte.

Output ``DIR``:
- ``images/<index>.png``: the candidate crop, the object's 2D box in yellow and the perturbed box's
  wireframe in red (:func:`candidate_crop`, the render module's crop and wireframe);
- ``train.jsonl``: one chat record per line, ``{"id", "messages": [{"role": "user", "content": [{"type":
  "image", "image": "images/<index>.png"}, {"type": "text", "text": <scoring prompt>}]}, {"role":
  "assistant", "content": [{"type": "text", "text": <JSON answer>}]}], "images": [...], "labels", "total",
  "perturbation", "annotation_id", "category_shown"}``: the ``messages`` + ``images`` layout that
  LLaMA-Factory, ms-swift and TRL read; the answer is the JSON the ``vlm_score`` stage asks for;
- ``manifest.json``: counts per total and per criterion label, the seed, the prompt version, the bins.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datagen.geometry.boxes import canonicalize, rot_y
from datagen.geometry.camera import scale_intrinsics
from datagen.render.show import load_image
from datagen.render.style import LETTER_RGB, encode_png
from datagen.scoring.labels import BINS, CRITERIA, GRADED, TOTAL_MAX, box_errors, error_for_label, label_of
from datagen.store import Workspace

MAX_TRIES = 20
WIRE_RGB = LETTER_RGB["A"]  # the candidate's wireframe colour in every crop
CROP_SIDE = 448

OBJECTS_SQL = """
SELECT o.annotation_id, o.image_id, o.category_id, o.bbox_xyxy,
       o.gt_box3d.center_cam AS gt_center, o.gt_box3d.dimensions AS gt_dims, o.gt_box3d.R_cam AS gt_R,
       i.file_path, i.width, i.height, g.K_px, g.working_width, g.working_height
FROM objects o JOIN images i USING (image_id) JOIN geometry g USING (image_id)
WHERE o.gt_box3d IS NOT NULL
ORDER BY o.image_id, o.annotation_id
"""


def _rng(seed: int, *key: object) -> np.random.Generator:
    h = hashlib.sha256(json.dumps([seed, *[str(k) for k in key]]).encode()).digest()
    return np.random.default_rng(int.from_bytes(h[:8], "little"))


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def target_labels(total: int, rng: np.random.Generator) -> dict[str, int]:
    """Labels (category 0|1, five 0..2) summing to ``total`` (0..11), uniform among such vectors."""
    if not 0 <= total <= TOTAL_MAX:
        raise ValueError(f"total must be in 0..{TOTAL_MAX}, got {total}")
    while True:
        v = [int(rng.integers(0, 2))] + [int(x) for x in rng.integers(0, 3, size=len(GRADED))]
        if sum(v) == total:
            return dict(zip(CRITERIA, v, strict=True))


@dataclass
class Perturbed:
    center: np.ndarray
    dims: np.ndarray
    R: np.ndarray
    perturbation: dict[str, Any]


def perturb_box(gc: np.ndarray, gd: np.ndarray, gR: np.ndarray, labels: dict[str, int],
                rng: np.random.Generator) -> Perturbed:
    """A copy of the (canonical) GT box whose error per graded criterion lies in ``labels``' bin."""
    e = {c: error_for_label(c, labels[c], float(rng.random())) for c in GRADED}
    p: dict[str, Any] = {f"{c}_error": round(e[c], 6) for c in GRADED}
    yaw_sign = float(rng.choice([-1.0, 1.0]))
    R = gR @ rot_y(np.radians(yaw_sign * e["rotation"])) @ _rot_x(np.radians(float(rng.choice([-1, 1]))
                                                                             * e["tilt"]))
    a = np.array([1.0, -0.5, -0.5])[rng.permutation(3)] * float(rng.choice([-1.0, 1.0]))
    s_sign = float(rng.choice([-1.0, 1.0]))
    dims = gd * np.exp(s_sign * e["scale"] + e["shape"] * a)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    center = gc + u * e["translation"] * abs(gc[2])
    p.update(yaw_sign=yaw_sign, scale_sign=s_sign, shape_axes=[round(float(x), 3) for x in a],
             translation_dir=[round(float(x), 6) for x in u])
    return Perturbed(center, dims, R, p)


def measured_labels(box: Perturbed, gc: np.ndarray, gd: np.ndarray, gR: np.ndarray) -> dict[str, int]:
    """The graded labels of ``box`` measured against the GT (the same bins the scorer learns)."""
    err = box_errors(box.center[None], box.dims[None], box.R[None], gc[None], gd[None], gR[None])
    return {c: int(label_of(c, err[c])[0]) for c in GRADED}


def candidate_crop(rgb: np.ndarray, K_orig: np.ndarray, box_xyxy: np.ndarray, center: np.ndarray, dims: np.ndarray,
                   R: np.ndarray, margin: float = 0.3, out_side: int = CROP_SIDE) -> np.ndarray:
    """The scoring crop, exactly as the ``vlm_score`` stage renders it for the VLM
    (:func:`datagen.vlm.crops.wireframe_crop`: the render module's crop around the 2D box with
    ``margin``, the 2D box in yellow, the candidate's wireframe in :data:`WIRE_RGB`). rgb (H, W, 3)
    uint8 original image; K_orig (3, 3) for it; box_xyxy (4,) px of the original; the box in the
    camera frame (m). -> (h, w, 3) uint8, longer side ``out_side``."""
    from datagen.vlm.crops import wireframe_crop

    return wireframe_crop(rgb, K_orig, box_xyxy, center, dims, R, margin, out_side)


def _other_category(cat: str, names: list[str], rng: np.random.Generator) -> str | None:
    others = [n for n in names if n != cat]
    return str(others[int(rng.integers(0, len(others)))]) if others else None


def make_sft(ws: Workspace, out: Path | str, per_object: int = 6, seed: int = 0,
             prompt: tuple[str, str] | None = None) -> dict[str, Any]:
    """Write the fine-tuning set to ``out`` (see the module docstring); returns the manifest.

    ``prompt`` (text, version): the scoring prompt; default the ``vlm_score`` stage's (its
    ``[vlm_score] prompt`` file, :func:`datagen.prompts.load`). ``{category}`` in it is replaced by the
    name shown, as the stage does. Crops use the workspace's ``[vlm_score] margin`` and ``out_side``."""
    if per_object < 1:
        raise ValueError(f"--per-object must be >= 1, got {per_object}")
    if prompt is None:
        from datagen.prompts import load as load_prompt

        prompt = load_prompt(ws.config()["vlm_score"].prompt)
    prompt_text, prompt_version = prompt
    crop_cfg = ws.config()["vlm_score"]  # the crop the scorer will see: the workspace's margin and size
    objs = ws.query(OBJECTS_SQL).to_pylist()
    if not objs:
        raise ValueError(f"{ws.root}: no objects with a ground-truth 3D box and a geometry row "
                         "(make-sft needs a synth or omni3d ingest and the geometry stage)")
    names = sorted({str(r["category_id"]) for r in objs}
                   | {str(r["category_id"]) for r in ws.query("SELECT category_id FROM categories").to_pylist()})
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    image_cache: tuple[str, np.ndarray] | None = None
    redrawn = 0
    for j, o in enumerate(objs):
        if image_cache is None or image_cache[0] != o["image_id"]:
            image_cache = (o["image_id"], load_image(o["file_path"], int(o["width"]), int(o["height"]), o["image_id"]))
        rgb = image_cache[1]
        K = scale_intrinsics(np.asarray(o["K_px"], np.float64), o["width"] / o["working_width"],
                             o["height"] / o["working_height"])
        gd, gR = canonicalize(np.asarray(o["gt_dims"], np.float64)[None], np.asarray(o["gt_R"], np.float64)[None])
        gd, gR, gc = gd[0], gR[0], np.asarray(o["gt_center"], np.float64)
        for k in range(per_object):
            rng = _rng(seed, o["annotation_id"], k)
            want = target_labels((j * per_object + k + seed) % (TOTAL_MAX + 1), rng)
            shown = o["category_id"]
            if want["category"] == 0:
                shown = _other_category(str(o["category_id"]), names, rng)
                if shown is None:  # a one-category workspace cannot show a wrong name
                    want["category"], shown = 1, o["category_id"]
            for _ in range(MAX_TRIES):
                box = perturb_box(gc, gd, gR, want, rng)
                got = measured_labels(box, gc, gd, gR)
                if all(got[c] == want[c] for c in GRADED):
                    break
                redrawn += 1
            labels = {"category": want["category"], **got}
            idx = len(records)
            crop = candidate_crop(rgb, K, np.asarray(o["bbox_xyxy"], np.float64), box.center, box.dims, box.R,
                                  crop_cfg.margin, crop_cfg.out_side)
            rel = f"images/{idx:06d}.png"
            tmp = out / (rel + ".tmp")
            tmp.write_bytes(encode_png(crop))
            tmp.replace(out / rel)
            answer = json.dumps({c: labels[c] for c in CRITERIA})
            text = prompt_text.replace("{category}", str(shown))
            records.append({
                "id": f"{o['annotation_id']}#{k}", "annotation_id": o["annotation_id"], "category": o["category_id"],
                "category_shown": shown, "labels": labels, "total": int(sum(labels.values())),
                "box": {"center_cam": box.center.round(6).tolist(), "dimensions": box.dims.round(6).tolist(),
                        "R_cam": box.R.round(8).tolist()},
                "perturbation": box.perturbation, "images": [rel],
                "messages": [
                    {"role": "user", "content": [{"type": "image", "image": rel}, {"type": "text", "text": text}]},
                    {"role": "assistant", "content": [{"type": "text", "text": answer}]},
                ],
            })
    tmp = out / "train.jsonl.tmp"
    tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    tmp.replace(out / "train.jsonl")
    manifest = {
        "records": len(records), "objects": len(objs), "per_object": per_object, "seed": seed,
        "workspace": str(ws.root), "prompt_version": prompt_version, "redrawn": redrawn,
        "by_total": {str(t): int(n) for t, n in sorted(Counter(r["total"] for r in records).items())},
        "by_label": {c: {str(v): int(n) for v, n in sorted(Counter(r["labels"][c] for r in records).items())}
                     for c in CRITERIA},
        "bins": {k: list(v) for k, v in BINS.items()}, "wire_rgb": list(WIRE_RGB),
        "crop": {"margin": crop_cfg.margin, "out_side": crop_cfg.out_side},
    }
    tmp = out / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    tmp.replace(out / "manifest.json")
    return manifest
