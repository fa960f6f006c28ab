"""A torch Dataset over an Omni3D-format export (what ``datagen export`` writes), and its collate.

Export layout read here::

    DIR/{split}.json                                 Omni3D json: info, images, categories, annotations
    DIR/depth/{split}/{dataset_id}_{image_id}.npz    optional, key "depth", millimetres (float or uint16), 0 = none

Image ``file_path`` is absolute or relative to DIR. Unknown values in the json are -1 (a scalar
or a list of -1). Conventions (ARCHITECTURE.md): camera frame x right, y down, z forward, metres;
XYXY pixel boxes with pixel centres at integer coordinates; boxes as ``center_cam`` (3) m,
``dimensions`` (W, H, L) m, ``R_cam`` (3, 3) whose columns are the local axes (x spans L, y spans
H, z spans W); 10-D form (center, W, H, L, qw, qx, qy, qz).

Two views of the same export:

- ``mode="image"``: one item per image, every annotation of it.
- ``mode="prompt"``: one item per (image, category present in it), as WildDet3D batches ("we batch
  at the per-prompt level ... every unique text category yields a separate batch entry"): the
  image, the category name as the text prompt, and that category's instances only. With
  ``prompt="box"`` or ``"point"`` each instance also gets a jittered box prompt or point prompts
  sampled inside its mask (inside its box when it has no mask), and one instance is drawn as the
  single target of a geometric query; all of it seeded by (seed, epoch, image id, category id).

Annotations are parsed once into flat numpy arrays (not kept as json dicts), so DataLoader
workers do not copy-on-write a million Python objects.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from PIL import Image, ImageOps
from torch.utils.data import Dataset

from datagen.geometry import to_10d
from training.encoding import encode_boxes
from training.prompts import jitter_boxes, prompt_rng, sample_points

__all__ = ["HUMAN_QUALITIES", "PER_BOX_KEYS", "SELECTION_METHODS", "Omni3DExportDataset", "collate",
           "load_depth_mm_npz"]

Mode = Literal["image", "prompt"]
PromptKind = Literal["text", "box", "point"]

# Per-instance fields (first dim = instances) and the value collate pads them with.
PER_BOX_KEYS: dict[str, float | bool | int] = {
    "boxes2d": 0.0,
    "center_cam": 0.0,
    "dimensions": 0.0,
    "R_cam": 0.0,
    "boxes3d": 0.0,
    "targets3d": 0.0,
    "category_ids": -1,
    "annotation_ids": -1,
    "ignore": True,
    "valid3d": False,
    "prompt_boxes": 0.0,
    "prompt_points": 0.0,
    "prompt_labels": -1,
    "selection_method": -1,
    "human_quality": -1,
    "score_total": -1,
}

# How each exported box was chosen (export field ``selection_method``) and the annotator's rating
# (``human_quality``): items carry their index here, -1 when the export has none.
SELECTION_METHODS = ("human", "vlm", "geometric", "policy")
HUMAN_QUALITIES = ("good_fit", "acceptable", "unacceptable_3d", "unacceptable_2d")

# Tolerance on |R^T R - I| for an exported R_cam to count as a rotation (exports round to ~1e-6).
_ROT_TOL = 1e-3


def load_depth_mm_npz(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an export depth map: ``.npz`` key ``depth`` in millimetres (float or uint16) -> (H, W) float32 m.

    0, negative and non-finite values mean "no measurement" and come back as 0.
    """
    with np.load(path) as f:
        mm = np.asarray(f["depth"], dtype=np.float64)
    if mm.ndim == 3 and mm.shape[-1] == 1:
        mm = mm[..., 0]
    if mm.ndim != 2:
        raise ValueError(f"{path}: depth must be (H, W), got {mm.shape}")
    m = mm / 1000.0
    m[~np.isfinite(m) | (m <= 0)] = 0.0
    return m.astype(np.float32)


def _vec(value: Any, n: int) -> np.ndarray:
    """A json field as a float vector of length n; NaNs when unknown (-1 scalar, None, wrong size)."""
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return np.full(n, np.nan)
    if a.size != n:
        return np.full(n, np.nan)
    return a


def _box2d(ann: dict[str, Any]) -> np.ndarray:
    """The 2D box of an annotation, XYXY px: bbox2D_tight, else bbox2D_trunc, else bbox2D_proj.

    The tight box (from the 2D source's mask/box) is what a 2D detector is trained on; the
    projected boxes are fallbacks for annotations whose 2D box is unknown. NaN if none is valid.
    """
    for key in ("bbox2D_tight", "bbox2D_trunc", "bbox2D_proj"):
        b = _vec(ann.get(key), 4)
        if np.all(np.isfinite(b)) and not np.all(b == -1) and b[2] >= b[0] and b[3] >= b[1]:
            return b
    return np.full(4, np.nan)


def _usable_3d(center: np.ndarray, dims: np.ndarray, R: np.ndarray) -> bool:
    """A box that can be encoded: finite, in front of the camera, positive sizes, R a rotation."""
    if not (np.all(np.isfinite(center)) and np.all(np.isfinite(dims)) and np.all(np.isfinite(R))):
        return False
    if center[2] <= 0 or np.any(dims <= 0):
        return False
    return bool(np.abs(R.T @ R - np.eye(3)).max() < _ROT_TOL and np.linalg.det(R) > 0)


class Omni3DExportDataset(Dataset):
    """Items of an Omni3D-format export, per image or per (image, category) prompt.

    Args:
        export_dir: the export folder DIR.
        split: reads ``DIR/{split}.json`` and depth under ``DIR/depth/{split}/``.
        mode: ``"image"`` (one item per image) or ``"prompt"`` (one per image and category present).
        load_depth: read the depth npz when present (else ``depth`` is None).
        prompt: in prompt mode, ``"text"`` only, or also ``"box"`` (jittered 2D boxes) or ``"point"``.
        seed: seeds the prompt sampling together with (epoch, image id, category id).
        transform: callable(item) -> item, applied to the raw fields (image, K, depth, boxes2d,
            center_cam, dimensions, R_cam, prompts) before the derived ``boxes3d`` and ``targets3d``
            are computed, so a resize/flip that updates K and the boxes keeps the targets consistent.
        num_points: point prompts per instance (``prompt="point"``).
        box_noise_frac, max_box_noise_px: box-prompt jitter (std = frac x side, capped), see
            :func:`training.prompts.jitter_boxes`.
        encode_targets: add ``targets3d`` (N, 12), the WildDet3D encoding of each box relative to
            its ``boxes2d`` (zeros where ``valid3d`` is False).
        selection_methods: only boxes chosen by these methods (``SELECTION_METHODS``: e.g.
            ``("human",)`` trains on human-verified boxes only) count as 3D targets; the others are
            kept as ignore regions (``ignore`` True, ``valid3d`` False). None: every method.
        min_score_total: likewise, only boxes whose scorer total (export field ``score_total``) is at
            least this count; boxes without a score are ignored when it is set.

    Item (image mode), N instances::

        image (3, H, W) uint8; K (3, 3) float32 px; depth (H, W) float32 m (0 = no measurement) or None
        image_id, dataset_id: int; file_path: str
        boxes2d (N, 4) float32 XYXY px (tight, else trunc, else proj box; NaN if none)
        center_cam (N, 3), dimensions (N, 3) (W, H, L), R_cam (N, 3, 3): float32, camera frame, m
        boxes3d (N, 10) float32 (center, W, H, L, qw, qx, qy, qz)
        targets3d (N, 12) float32 (see training.encoding)
        category_ids (N,) int64; annotation_ids (N,) int64
        valid3d (N,) bool: the export's valid3D and a usable box (finite, z > 0, sizes > 0, R in SO(3))
        ignore (N,) bool: ignore3D == 1, or not valid3d
        selection_method (N,) int64: index into SELECTION_METHODS of how the box was chosen, -1 unknown
        human_quality (N,) int64: index into HUMAN_QUALITIES of the annotator's rating, -1 none
        score_total (N,) int64: the scorer's total (0..11) of the exported box, -1 none

    Rows without a usable 3D box carry the placeholder center 0, dims 1, R = I (boxes3d identity
    quaternion) so no NaN reaches a loss; mask them with ``valid3d`` / ``ignore``.
    Prompt mode adds ``text`` (the category name), ``category_id`` (int), ``prompt_type`` and, for
    box prompts, ``prompt_boxes`` (N, 4) float32 px; for point prompts ``prompt_points``
    (N, P, 2) float32 (u, v) px and ``prompt_labels`` (N, P) int64 (1 positive, -1 none); for
    both, ``prompt_target`` (int): the instance a single-target geometric query is assigned to
    (drawn among non-ignored instances with a 2D box when there are any; -1 when none has a box).
    """

    def __init__(
        self,
        export_dir: str | os.PathLike[str],
        split: str,
        mode: Mode = "image",
        load_depth: bool = True,
        prompt: PromptKind = "text",
        seed: int = 0,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        num_points: int = 1,
        box_noise_frac: float = 0.1,
        max_box_noise_px: float = 20.0,
        encode_targets: bool = True,
        selection_methods: Sequence[str] | None = None,
        min_score_total: int | None = None,
    ) -> None:
        if mode not in ("image", "prompt"):
            raise ValueError(f"mode must be 'image' or 'prompt', got {mode!r}")
        if prompt not in ("text", "box", "point"):
            raise ValueError(f"prompt must be 'text', 'box' or 'point', got {prompt!r}")
        if num_points < 1:
            raise ValueError("num_points must be >= 1")
        unknown = sorted(set(selection_methods or ()) - set(SELECTION_METHODS))
        if unknown:
            raise ValueError(f"unknown selection methods {unknown}; choose from {', '.join(SELECTION_METHODS)}")
        self.selection_methods = tuple(selection_methods) if selection_methods is not None else None
        self.min_score_total = min_score_total
        self.export_dir = Path(export_dir)
        self.split = split
        self.mode = mode
        self.load_depth = load_depth
        self.prompt = prompt
        self.seed = int(seed)
        self.epoch = 0
        self.transform = transform
        self.num_points = int(num_points)
        self.box_noise_frac = float(box_noise_frac)
        self.max_box_noise_px = float(max_box_noise_px)
        self.encode_targets = encode_targets

        with open(self.export_dir / f"{split}.json") as f:
            data = json.load(f)
        self.info: dict[str, Any] = data.get("info", {})
        self._index_images(data["images"])
        self.category_names: dict[int, str] = {int(c["id"]): str(c["name"]) for c in data.get("categories", [])}
        self._index_annotations(data.get("annotations", []))
        self._index_prompts()

    # ------------------------------------------------------------------ indexing

    def _index_images(self, images: Sequence[dict[str, Any]]) -> None:
        n = len(images)
        self.image_ids = np.array([int(im["id"]) for im in images], dtype=np.int64)
        self.dataset_ids = np.array([int(im.get("dataset_id", -1)) for im in images], dtype=np.int64)
        self.widths = np.array([int(im["width"]) for im in images], dtype=np.int64)
        self.heights = np.array([int(im["height"]) for im in images], dtype=np.int64)
        self.Ks = np.zeros((n, 3, 3), dtype=np.float64)
        for i, im in enumerate(images):
            self.Ks[i] = np.asarray(im["K"], dtype=np.float64).reshape(3, 3)
        # One string array instead of n Python str objects, for the same copy-on-write reason.
        self.file_paths = np.array([str(im["file_path"]) for im in images])
        self._image_pos = {int(iid): i for i, iid in enumerate(self.image_ids)}
        if len(self._image_pos) != n:
            raise ValueError(f"{self.split}.json has duplicate image ids")

    def _index_annotations(self, anns: Sequence[dict[str, Any]]) -> None:
        a = [x for x in anns if int(x["image_id"]) in self._image_pos]
        img_pos = np.array([self._image_pos[int(x["image_id"])] for x in a], dtype=np.int64)
        order = np.argsort(img_pos, kind="stable")
        a = [a[j] for j in order]
        img_pos = img_pos[order]
        m = len(a)
        self.ann_ids = np.array([int(x.get("id", -1)) for x in a], dtype=np.int64)
        self.ann_cats = np.array([int(x["category_id"]) for x in a], dtype=np.int64)
        self.ann_boxes2d = np.stack([_box2d(x) for x in a]) if m else np.zeros((0, 4))
        center = np.zeros((m, 3))
        dims = np.ones((m, 3))
        R = np.tile(np.eye(3), (m, 1, 1))
        valid3d = np.zeros(m, dtype=bool)
        ignore3d = np.zeros(m, dtype=bool)
        has_seg = np.zeros(m, dtype=bool)
        segs: list[str] = []
        for j, x in enumerate(a):
            c, d = _vec(x.get("center_cam"), 3), _vec(x.get("dimensions"), 3)
            r = _vec(x.get("R_cam"), 9).reshape(3, 3)
            if x.get("valid3D") in (True, 1) and _usable_3d(c, d, r):
                center[j], dims[j], R[j], valid3d[j] = c, d, r, True
            ignore3d[j] = x.get("ignore3D", 0) in (1, True)
            seg = x.get("segmentation")
            has_seg[j] = bool(seg)
            # Masks stay json text until an item needs them: decoding every RLE upfront is slow and big.
            segs.append(json.dumps(seg) if seg else "")
            if x.get("category_name") and int(x["category_id"]) not in self.category_names:
                self.category_names[int(x["category_id"])] = str(x["category_name"])
        self.ann_method = np.array([SELECTION_METHODS.index(x["selection_method"])
                                    if x.get("selection_method") in SELECTION_METHODS else -1 for x in a], np.int64)
        self.ann_quality = np.array([HUMAN_QUALITIES.index(x["human_quality"])
                                     if x.get("human_quality") in HUMAN_QUALITIES else -1 for x in a], np.int64)
        self.ann_score = np.array([int(x["score_total"]) if x.get("score_total") is not None else -1 for x in a],
                                  np.int64)
        self.ann_ignore_reasons = [tuple(x.get("ignore_reasons") or ()) for x in a]
        if self.selection_methods is not None:
            keep = np.isin(self.ann_method, [SELECTION_METHODS.index(m) for m in self.selection_methods])
            valid3d &= keep
        if self.min_score_total is not None:
            valid3d &= self.ann_score >= self.min_score_total
        self.ann_center, self.ann_dims, self.ann_R = center, dims, R
        self.ann_valid3d = valid3d
        self.ann_ignore = ignore3d | ~valid3d
        self.ann_segs = np.array(segs, dtype=object) if m else np.zeros(0, dtype=object)
        self.ann_has_seg = has_seg
        # Annotations of image i are rows ann_start[i]:ann_start[i + 1].
        self.ann_start = np.searchsorted(img_pos, np.arange(len(self.image_ids) + 1), side="left")

    def _index_prompts(self) -> None:
        pairs = []
        for i in range(len(self.image_ids)):
            s, e = self.ann_start[i], self.ann_start[i + 1]
            for cat in np.unique(self.ann_cats[s:e]):
                pairs.append((i, int(cat)))
        self.prompt_entries = np.array(pairs, dtype=np.int64).reshape(-1, 2)  # (image position, category id)

    def set_epoch(self, epoch: int) -> None:
        """Re-draw prompts per epoch (same seed and epoch -> same prompts)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.image_ids) if self.mode == "image" else len(self.prompt_entries)

    # ------------------------------------------------------------------ loading

    def image_path(self, i: int) -> Path:
        p = Path(str(self.file_paths[i]))
        return p if p.is_absolute() else self.export_dir / p

    def depth_path(self, i: int) -> Path:
        return self.export_dir / "depth" / self.split / f"{self.dataset_ids[i]}_{self.image_ids[i]}.npz"

    def _load_image(self, i: int) -> torch.Tensor:
        w, h = int(self.widths[i]), int(self.heights[i])
        with Image.open(self.image_path(i)) as im:
            if im.size != (w, h):
                # A camera JPEG whose EXIF rotation the exporter applied: K and boxes refer to the upright image.
                im = ImageOps.exif_transpose(im)
            if im.size != (w, h):
                raise ValueError(
                    f"{self.image_path(i)}: image is {im.size[0]}x{im.size[1]} but the export says {w}x{h}; "
                    "K and the boxes would not match"
                )
            arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
        return torch.from_numpy(arr.copy()).permute(2, 0, 1).contiguous()

    def _load_depth(self, i: int) -> torch.Tensor | None:
        if not self.load_depth:
            return None
        path = self.depth_path(i)
        if not path.exists():
            return None
        d = load_depth_mm_npz(path)
        if d.shape != (int(self.heights[i]), int(self.widths[i])):
            raise ValueError(f"{path}: depth is {d.shape}, image is {(int(self.heights[i]), int(self.widths[i]))}")
        return torch.from_numpy(d)

    def _base_item(self, i: int, rows: np.ndarray) -> dict[str, Any]:
        return {
            "image": self._load_image(i),
            "K": torch.from_numpy(self.Ks[i].astype(np.float32)),
            "depth": self._load_depth(i),
            "image_id": int(self.image_ids[i]),
            "dataset_id": int(self.dataset_ids[i]),
            "file_path": str(self.file_paths[i]),
            "boxes2d": torch.from_numpy(self.ann_boxes2d[rows].astype(np.float32)).reshape(-1, 4),
            "center_cam": torch.from_numpy(self.ann_center[rows].astype(np.float32)).reshape(-1, 3),
            "dimensions": torch.from_numpy(self.ann_dims[rows].astype(np.float32)).reshape(-1, 3),
            "R_cam": torch.from_numpy(self.ann_R[rows].astype(np.float32)).reshape(-1, 3, 3),
            "category_ids": torch.from_numpy(self.ann_cats[rows]),
            "annotation_ids": torch.from_numpy(self.ann_ids[rows]),
            "valid3d": torch.from_numpy(self.ann_valid3d[rows]),
            "ignore": torch.from_numpy(self.ann_ignore[rows]),
            "selection_method": torch.from_numpy(self.ann_method[rows]),
            "human_quality": torch.from_numpy(self.ann_quality[rows]),
            "score_total": torch.from_numpy(self.ann_score[rows]),
        }

    def _add_prompts(self, item: dict[str, Any], i: int, cat: int, rows: np.ndarray) -> None:
        item["text"] = self.category_names.get(cat, str(cat))
        item["category_id"] = cat
        item["prompt_type"] = self.prompt
        if self.prompt == "text":
            return
        rng = prompt_rng(self.seed, int(self.image_ids[i]), cat, self.epoch)
        boxes = self.ann_boxes2d[rows]
        size = (int(self.widths[i]), int(self.heights[i]))
        has_box = np.all(np.isfinite(boxes), axis=1)
        pool = np.flatnonzero(has_box & ~self.ann_ignore[rows])
        if pool.size == 0:
            pool = np.flatnonzero(has_box)
        item["prompt_target"] = int(rng.choice(pool)) if pool.size else -1
        if self.prompt == "box":
            jittered = jitter_boxes(boxes, rng, size, self.box_noise_frac, self.max_box_noise_px)
            item["prompt_boxes"] = torch.from_numpy(jittered.astype(np.float32))
        else:
            segs = [json.loads(s) if s else None for s in self.ann_segs[rows]]
            pts, labels = sample_points(segs, boxes, size, self.num_points, rng)
            item["prompt_points"] = torch.from_numpy(pts.astype(np.float32))
            item["prompt_labels"] = torch.from_numpy(labels)

    def _add_derived(self, item: dict[str, Any]) -> None:
        center = item["center_cam"].double().numpy()
        dims = item["dimensions"].double().numpy()
        R = item["R_cam"].double().numpy()
        valid = item["valid3d"].numpy()
        n = center.shape[0]
        item["boxes3d"] = torch.from_numpy(to_10d(center, dims, R).astype(np.float32)).reshape(n, 10)
        if self.encode_targets:
            t = np.zeros((n, 12))
            ok = valid & np.all(np.isfinite(item["boxes2d"].numpy()), axis=1)
            if ok.any():
                t[ok] = encode_boxes(
                    center[ok], dims[ok], R[ok], item["boxes2d"].double().numpy()[ok], item["K"].double().numpy()
                )
            item["targets3d"] = torch.from_numpy(t.astype(np.float32))

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if idx < 0:
            idx += len(self)
        if not 0 <= idx < len(self):
            raise IndexError(idx)
        if self.mode == "image":
            i = idx
            rows = np.arange(self.ann_start[i], self.ann_start[i + 1])
            item = self._base_item(i, rows)
        else:
            i, cat = (int(x) for x in self.prompt_entries[idx])
            s, e = self.ann_start[i], self.ann_start[i + 1]
            rows = s + np.flatnonzero(self.ann_cats[s:e] == cat)
            item = self._base_item(i, rows)
            self._add_prompts(item, i, cat, rows)
        if self.transform is not None:
            item = self.transform(item)
        self._add_derived(item)
        return item


def _pad_stack(values: list[torch.Tensor], fill: float | bool | int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack (n_i, ...) tensors into (B, max n, ...) filled with ``fill``; also the (B, max n) bool mask."""
    n_max = max(v.shape[0] for v in values)
    out = torch.full((len(values), n_max, *values[0].shape[1:]), fill, dtype=values[0].dtype)
    mask = torch.zeros(len(values), n_max, dtype=torch.bool)
    for b, v in enumerate(values):
        out[b, : v.shape[0]] = v
        mask[b, : v.shape[0]] = True
    return out, mask


def collate(batch: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch items of :class:`Omni3DExportDataset`, padding what varies.

    - ``image`` (B, 3, H_max, W_max) uint8, zero-padded at the bottom/right (so K stays valid),
      with ``image_sizes`` (B, 2) int64 = (H, W) of each image.
    - ``depth`` (B, H_max, W_max) float32 m, 0 where padded or missing, with ``has_depth`` (B,) bool;
      None when no item has depth.
    - per-instance fields (:data:`PER_BOX_KEYS`) -> (B, N_max, ...), padded with ignore = True,
      valid3d = False, ids = -1, prompt_labels = -1, zeros elsewhere; ``box_mask`` (B, N_max) bool
      marks the real rows and ``num_boxes`` (B,) int64 counts them.
    - other tensors of equal shape are stacked (``K`` -> (B, 3, 3)); ints/floats become tensors;
      everything else (``text``, ``file_path``, ``prompt_type``) stays a list.
    """
    if not batch:
        raise ValueError("empty batch")
    out: dict[str, Any] = {}
    images = [b["image"] for b in batch]
    h_max = max(im.shape[-2] for im in images)
    w_max = max(im.shape[-1] for im in images)
    img = torch.zeros(len(batch), images[0].shape[0], h_max, w_max, dtype=images[0].dtype)
    for j, im in enumerate(images):
        img[j, :, : im.shape[-2], : im.shape[-1]] = im
    out["image"] = img
    out["image_sizes"] = torch.tensor([[im.shape[-2], im.shape[-1]] for im in images], dtype=torch.int64)

    depths = [b.get("depth") for b in batch]
    if all(d is None for d in depths):
        out["depth"] = None
    else:
        dep = torch.zeros(len(batch), h_max, w_max, dtype=torch.float32)
        for j, d in enumerate(depths):
            if d is not None:
                dep[j, : d.shape[-2], : d.shape[-1]] = d
        out["depth"] = dep
    out["has_depth"] = torch.tensor([d is not None for d in depths], dtype=torch.bool)

    mask: torch.Tensor | None = None
    for key in batch[0]:
        if key in ("image", "depth"):
            continue
        values = [b.get(key) for b in batch]
        if key in PER_BOX_KEYS and all(isinstance(v, torch.Tensor) for v in values):
            out[key], mask = _pad_stack(values, PER_BOX_KEYS[key])
        elif all(isinstance(v, torch.Tensor) for v in values) and len({tuple(v.shape) for v in values}) == 1:
            out[key] = torch.stack(values)
        elif all(isinstance(v, bool) for v in values):
            out[key] = torch.tensor(values, dtype=torch.bool)
        elif all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            out[key] = torch.tensor(values, dtype=torch.int64)
        elif all(isinstance(v, float) for v in values):
            out[key] = torch.tensor(values, dtype=torch.float32)
        else:
            out[key] = list(values)
    if mask is not None:
        out["box_mask"] = mask
        out["num_boxes"] = mask.sum(dim=1)
    return out
