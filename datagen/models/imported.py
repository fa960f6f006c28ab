"""Depth backend ``import``: depth, K and gravity someone computed already, read from a folder.

Settings ``[geometry.import]``: ``root`` (the folder; relative paths are the workspace's) and
``layout``:

- ``wilddet3d`` (the WildDet3D release, and what ``datagen export`` writes): Omni3D JSON files under
  ``root`` (``annotations``; default every ``*.json`` directly under it with an ``images`` list) give
  each image's ``K`` (px, at the JSON's ``width`` x ``height``) and, where present, our
  ``gravity_cam``; its depth is ``root/depth/{split}/{dataset_id}_{id}.npz``, key ``depth``, float32
  millimetres (0 = no value), ``split`` being ``info.split`` of the JSON, else its file stem (or the
  ``split`` setting).
- ``folder``: per image ``<stem>.npz`` (key ``depth``, millimetres) or ``<stem>.npy`` (metres) under
  ``root`` (also ``root/<relative dir>/<stem>``), plus ``root/cameras.csv`` (columns ``image, fx, fy,
  cx, cy`` and optionally ``gx, gy, gz``) or ``root/cameras.json`` (a list of ``{"image", "K",
  "gravity_cam"?}``); K at the original image resolution, pixel centres at integers.

Images are matched to the workspace's by the export's ``datagen_id`` (our own exports), else the
resolved file path, else the longest unique trailing part of the path (``train2017/000000139.jpg``).
The depth map's resolution is the working resolution; K is rescaled to it. The intrinsics and gravity
backends ``depth_model`` answer with the imported K and gravity.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from datagen.config import Config, Section
from datagen.engine.contract import RowError
from datagen.geometry.camera import scale_intrinsics
from datagen.models.base import DepthBackend, DepthOutput, ImageInput


class ImportSettings(Section):
    """Depth, K and gravity computed elsewhere (the WildDet3D release, our own export, a folder)."""

    root: str = Field("", description="folder of the imported geometry (relative: to the workspace)")
    layout: Literal["wilddet3d", "folder"] = Field(
        "wilddet3d", description="wilddet3d: Omni3D JSON + depth/{split}/{dataset_id}_{image_id}.npz (mm); "
        "folder: <stem>.npz|.npy + cameras.csv|json")
    annotations: list[str] = Field([], description="wilddet3d: Omni3D JSON files under root (default: every "
                                   "*.json directly under root)")
    split: str = Field("", description="wilddet3d: the depth/{split} folder (default: the JSON's info.split, "
                       "else its file stem)")


@dataclass
class ImportEntry:
    """One imported image: its path as the source names it, size, K (3, 3) px at that size, gravity,
    depth file, and our id when the source is our own export."""

    file_path: str
    width: int | None
    height: int | None
    K_px: np.ndarray | None
    gravity_cam: np.ndarray | None
    depth_path: Path | None
    datagen_id: str | None = None
    origin: str = ""


class ImageIndex:
    """Entries of an imported source, looked up by workspace image (see the module docstring)."""

    def __init__(self, entries: list[ImportEntry], root: Path):
        self.entries = entries
        self.root = root
        self.by_id = {e.datagen_id: e for e in entries if e.datagen_id}
        self.by_path: dict[str, ImportEntry] = {}
        self.by_name: dict[str, list[ImportEntry]] = {}
        for e in entries:
            p = Path(e.file_path)
            if p.is_absolute() or (root / p).exists():
                self.by_path[str((root / p).resolve() if not p.is_absolute() else p.resolve())] = e
            self.by_name.setdefault(p.name, []).append(e)

    def lookup(self, image_id: str, file_path: str) -> ImportEntry | None:
        if image_id in self.by_id:
            return self.by_id[image_id]
        ours = Path(file_path)
        hit = self.by_path.get(str(ours.resolve()))
        if hit is not None:
            return hit
        best, best_n, tie = None, 0, False
        for e in self.by_name.get(ours.name, []):
            theirs = Path(e.file_path).parts
            n = 0
            while n < min(len(theirs), len(ours.parts)) and theirs[-1 - n] == ours.parts[-1 - n]:
                n += 1
            if n > best_n:
                best, best_n, tie = e, n, False
            elif n == best_n:
                tie = True
        return None if tie else best


def _vec(v: Any, n: int) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64)
    return a if a.size == n and np.all(np.isfinite(a)) else None


def read_wilddet3d(root: Path, settings: ImportSettings) -> list[ImportEntry]:
    """The images of the Omni3D JSON files under ``root`` with their depth files (not read yet)."""
    from datagen.ingest.jsonstream import JsonStream
    from datagen.ingest.report import IngestFormatError

    files = ([root / a for a in settings.annotations] if settings.annotations
             else sorted(p for p in root.glob("*.json") if p.is_file()))
    out: list[ImportEntry] = []
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"[geometry.import] annotations: {f} does not exist")
        try:
            stream = JsonStream(f, "Omni3D")
        except IngestFormatError:
            if settings.annotations:
                raise
            continue  # a JSON file beside the export that is not an Omni3D object
        info = next(iter(stream.items("info")), {}) or {}
        split = settings.split or (info.get("split") if isinstance(info, dict) else None) or f.stem
        n0 = len(out)
        for im in stream.items("images.item"):
            if not isinstance(im, dict) or "id" not in im or "file_path" not in im:
                continue
            K = _vec(im.get("K"), 9)
            out.append(ImportEntry(
                file_path=str(im["file_path"]), width=im.get("width"), height=im.get("height"),
                K_px=None if K is None else K.reshape(3, 3), gravity_cam=_vec(im.get("gravity_cam"), 3),
                depth_path=root / "depth" / split / f"{im.get('dataset_id', -1)}_{im['id']}.npz",
                datagen_id=im.get("datagen_id"), origin=f"{f.name} image {im['id']}"))
        if len(out) == n0 and settings.annotations:
            raise ValueError(f"[geometry.import] annotations: {f} lists no images")
    return out


def read_folder(root: Path) -> list[ImportEntry]:
    """The images of ``root/cameras.csv`` or ``root/cameras.json`` with their depth files."""
    rows: list[dict[str, Any]] = []
    if (root / "cameras.csv").is_file():
        with open(root / "cameras.csv", newline="") as fh:
            for r in csv.DictReader(fh):
                try:
                    fx, fy, cx, cy = (float(r[k]) for k in ("fx", "fy", "cx", "cy"))
                except (KeyError, TypeError, ValueError):
                    raise ValueError(f"{root / 'cameras.csv'}: row {r!r} needs numbers fx, fy, cx, cy") from None
                g = [r.get(k) for k in ("gx", "gy", "gz")]
                rows.append({"image": r.get("image", ""), "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                             "gravity_cam": [float(x) for x in g] if all(x not in (None, "") for x in g) else None})
    elif (root / "cameras.json").is_file():
        data = json.loads((root / "cameras.json").read_text())
        rows = data if isinstance(data, list) else [{"image": k, **v} for k, v in data.items()]
    else:
        raise FileNotFoundError(f"{root}: the folder layout needs cameras.csv or cameras.json")
    out = []
    for r in rows:
        image = str(r.get("image") or "")
        if not image:
            raise ValueError(f"{root}: a camera entry without 'image': {r!r}")
        K = _vec(r.get("K"), 9)
        rel = Path(image)
        depth = None
        for base in (root / rel.parent, root):
            for suffix in (".npz", ".npy"):
                if (base / (rel.stem + suffix)).is_file():
                    depth = base / (rel.stem + suffix)
                    break
            if depth is not None:
                break
        out.append(ImportEntry(image, r.get("width"), r.get("height"), None if K is None else K.reshape(3, 3),
                               _vec(r.get("gravity_cam"), 3), depth, origin=f"cameras entry {image}"))
    return out


def read_imported_depth(path: Path) -> np.ndarray:
    """float32 metres (0 = no value) from ``.npz`` (key ``depth``, millimetres) or ``.npy`` (metres)."""
    if path.suffix == ".npz":
        with np.load(path) as z:
            if "depth" not in z:
                raise ValueError(f"{path}: no key 'depth' (keys: {sorted(z.keys())})")
            d = np.asarray(z["depth"], dtype=np.float64) / 1000.0
    else:
        d = np.asarray(np.load(path), dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"{path}: depth of shape {d.shape}, expected (h, w)")
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


class ImportDepth(DepthBackend):
    name = "import"
    description = "depth, K and gravity computed elsewhere: [geometry.import] root, layout wilddet3d | folder"
    config_model = ImportSettings
    checkpoint_keys = ("root",)

    index: ImageIndex

    def _root(self) -> Path:
        root = Path(self.settings.root)  # type: ignore[attr-defined]
        if not root.is_absolute() and self.ws is not None:
            root = self.ws.root / root
        return root

    def setup(self, config: Config) -> None:
        super().setup(config)
        s: ImportSettings = self.settings  # type: ignore[assignment]
        root = self._root()
        entries = read_wilddet3d(root, s) if s.layout == "wilddet3d" else read_folder(root)
        if not entries:
            raise RuntimeError(f"[geometry.import] root = {root} ({s.layout}): no images found")
        self.index = ImageIndex(entries, root)

    def predict(self, images: list[ImageInput]) -> list[DepthOutput]:
        return [self._one(im) for im in images]

    def _one(self, im: ImageInput) -> DepthOutput:
        row = im.row
        e = self.index.lookup(im.image_id, row["file_path"])
        where = f"{row['file_path']} ({im.image_id})"
        if e is None:
            raise RowError("not_imported", f"{where}: no entry for this image under [geometry.import] root = "
                           f"{self.index.root}")
        if e.depth_path is None or not e.depth_path.is_file():
            raise RowError("no_depth", f"{where}: imported depth {e.depth_path or '(none)'} ({e.origin}) not found")
        try:
            depth = read_imported_depth(e.depth_path)
        except (ValueError, OSError) as err:
            raise RowError("bad_depth", f"{where}: {err}") from None
        h, w = depth.shape
        K = None
        if e.K_px is not None:
            # K is given at the source's size (ours when not given), then brought to the depth map's.
            sw, sh = (e.width or row["width"]), (e.height or row["height"])
            K = scale_intrinsics(e.K_px, w / sw, h / sh)
        g = None
        if e.gravity_cam is not None and np.linalg.norm(e.gravity_cam) > 0:
            g = e.gravity_cam / np.linalg.norm(e.gravity_cam)
        return DepthOutput(depth, K, g)
