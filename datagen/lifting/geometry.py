"""Per-image geometry: metric depth, the working resolution, intrinsics and gravity, each from a backend.

- Depth comes from the depth backend ``geometry.depth_backend`` (``sensor``: the ingested depth map;
  ``moge2``: MoGe-2 on the pixels; ``import``: depth someone computed already). The working
  resolution is the super-resolved image's when stage ``superres`` made one (the pixel backends read
  that image; a depth map of another size is resized to it, nearest neighbour, and the depth
  backend's K with it), else the depth map's; K is rescaled to it. A depth backend that is not ready
  is an error. Each backend's batched calls take at most its ``batch_size`` images.
- Intrinsics: the first of ``geometry.intrinsics_backends`` (default dataset, exif, depth_model,
  fallback) that answers with confidence >= ``intrinsics_min_confidence``; ``K_source`` records its
  name.
- Gravity: the first of ``geometry.gravity_backends`` (default dataset, floor, vanishing, upright)
  that answers with confidence >= ``gravity_min_confidence``. ``floor`` and ``vanishing`` are one step
  (at the place of the first of them in the list): when both answer and agree within
  ``gravity_agree_deg`` the result is their confidence-weighted mean (``gravity_source`` =
  ``floor+vanishing``), else the more confident one. The floor search is centred on the vanishing
  estimate when there is one. ``gravity_source`` records the answering backend.
- A listed intrinsics or gravity backend that is not ready (missing dependency or checkpoint) is
  skipped, with one warning per worker that the stage run records.
- The floor plane (objects standing on it extend down to it) is recorded in every case: the
  ``floor`` answer's when it agrees with the chosen gravity, else a fit centred on that gravity.
- Depth is stored once per image as a content-addressed float32 .npy artifact in metres.

Migration from the flags of schema 1: ``use_dataset_intrinsics = false`` drops ``dataset`` from
``intrinsics_backends``; ``use_dataset_gravity = false`` drops ``dataset`` and ``estimate_gravity =
false`` drops ``floor`` from ``gravity_backends`` (when the file does not set the lists itself).
Old rows' ``K_source`` ``default`` reads as ``fallback``, ``model`` as ``depth_model``;
``gravity_source`` ``estimated`` as ``floor``, ``model`` as ``perspectivefields``.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import Field, field_validator, model_validator

from datagen.config import Section
from datagen.engine.contract import GroupOutput, ItemError, Resources, RowError, error_of, rng_for
from datagen.geometry.camera import resize_nearest, scale_intrinsics
from datagen.lifting.pixels import load_rgb, load_sr_rgb
from datagen.models.base import (
    Backend,
    BackendState,
    DepthBackend,
    DepthOutput,
    GravityBackend,
    GravityOutput,
    ImageInput,
    IntrinsicsBackend,
    in_batches,
)
from datagen.store import Workspace
from schemas import GeometryRow

if TYPE_CHECKING:
    from datagen.config import Config
    from datagen.models.gravity import FloorGravity

COMBINED = "floor+vanishing"
LEGACY_FLAGS = ("use_dataset_intrinsics", "use_dataset_gravity", "estimate_gravity")


class GeometryConfig(Section):
    """Depth, intrinsics and gravity per image."""

    depth_backend: str = Field(
        "sensor", description="depth backend (see `datagen backends list`): sensor = the dataset's depth map, "
        "moge2 = MoGe-2 metric depth, import = depth computed elsewhere ([geometry.import])"
    )
    intrinsics_backends: list[str] = Field(
        ["dataset", "exif", "depth_model", "fallback"],
        description="intrinsics backends in order; the first that answers wins (depth_model = the depth "
        "backend's K, fallback = focal max(H, W) at the centre)",
    )
    gravity_backends: list[str] = Field(
        ["dataset", "floor", "vanishing", "upright"],
        description="gravity backends in order; the first that answers wins; floor and vanishing are combined "
        "when both answer",
    )
    intrinsics_min_confidence: float = Field(0.3, ge=0, le=1, description="an intrinsics answer below this "
                                             "confidence counts as none")
    gravity_min_confidence: float = Field(0.2, ge=0, le=1, description="a gravity answer below this confidence "
                                          "counts as none")
    gravity_agree_deg: float = Field(5.0, gt=0, le=180, description="floor and vanishing within this angle: their "
                                     "confidence-weighted mean, else the more confident one")
    batch_size: int = Field(8, gt=0, description="images per work group (read and written together; at least each "
                            "backend's own batch_size, [geometry.<name>] batch_size, which cuts its model calls)")
    gravity_max_angle_deg: float = Field(
        30.0, gt=0.0, le=90.0, description="floor normals within this angle of the camera's down"
    )
    gravity_distance_m: float = Field(0.03, gt=0.0, description="RANSAC inlier distance to the floor plane")
    gravity_iterations: int = Field(256, ge=1, le=100_000, description="RANSAC hypotheses for the floor plane")
    min_floor_inliers: int = Field(300, ge=0, description="fewer floor inliers than this: no floor plane")
    gravity_stride: int = Field(4, ge=1, description="pixel stride of the point cloud used for the floor fit")
    floor_max_below_share: float | None = Field(
        0.02, ge=0.0, le=1.0,
        description="(ours) the floor is the lowest large surface: a plane with more than this share of the low points "
        "under it is refused (a bed or table top filling the view); none: the plane with most inliers",
    )
    floor_full_share: float = Field(0.2, gt=0, le=1, description="floor inliers' share of the depth points that "
                                    "gives the floor answer its full confidence")
    floor_max_confidence: float = Field(
        0.5, gt=0, le=1, description="(ours) the floor answer's confidence at most: a plane fit cannot tell a floor "
        "from a large sloped surface (a duvet, a ramp), agreeing vertical edges rarely mislead, so a well-supported "
        "vanishing answer wins a disagreement")

    @model_validator(mode="before")
    @classmethod
    def _migrate_flags(cls, data: Any) -> Any:
        """The boolean flags of the first geometry config become entries of the ordered lists."""
        if not isinstance(data, dict) or not any(k in data for k in LEGACY_FLAGS):
            return data
        data = dict(data)
        use_k = data.pop("use_dataset_intrinsics", True)
        use_g = data.pop("use_dataset_gravity", True)
        est_g = data.pop("estimate_gravity", True)
        if "intrinsics_backends" not in data and not use_k:
            data["intrinsics_backends"] = ["exif", "depth_model", "fallback"]
        if "gravity_backends" not in data and (not use_g or not est_g):
            data["gravity_backends"] = [n for n in ["dataset", "floor", "vanishing", "upright"]
                                        if not (n == "dataset" and not use_g) and not (n == "floor" and not est_g)]
        return data

    @field_validator("depth_backend")
    @classmethod
    def _known_depth(cls, v: str) -> str:
        _check_names("depth", [v], "geometry.depth_backend")
        return v

    @field_validator("intrinsics_backends")
    @classmethod
    def _known_intrinsics(cls, v: list[str]) -> list[str]:
        _check_names("intrinsics", v, "geometry.intrinsics_backends")
        return v

    @field_validator("gravity_backends")
    @classmethod
    def _known_gravity(cls, v: list[str]) -> list[str]:
        _check_names("gravity", v, "geometry.gravity_backends")
        return v


def _check_names(kind: str, names: list[str], key: str) -> None:
    from datagen.models.registry import check_backend_name

    if not names:
        raise ValueError(f"{key}: name at least one {kind} backend")
    if len(set(names)) != len(names):
        raise ValueError(f"{key}: {names} names a backend twice")
    for n in names:
        try:
            check_backend_name(kind, n)
        except ValueError as e:
            raise ValueError(f"{key}: {e}") from None


FACTS = ("K_px", "gravity_cam", "depth_path", "depth_scale")


def merge_source_facts(sources: list[dict]) -> dict[str, dict[str, Any]]:
    """image_id -> camera/depth facts, each the first one given over the image's sources in ingest order
    (so COCO images gain the depth and K of an Omni3D file ingested later)."""
    out: dict[str, dict[str, Any]] = {}
    for r in sorted(sources, key=lambda r: (r["image_id"], r["ingest_batch"], r["source"])):
        f = out.setdefault(r["image_id"], dict.fromkeys(FACTS))
        if f["depth_path"] is None and r.get("depth_path"):
            f["depth_path"], f["depth_scale"] = r["depth_path"], r.get("depth_scale")
        for k in ("K_px", "gravity_cam"):
            if f[k] is None and r.get(k) is not None:
                f[k] = r[k]
    return out


def save_depth_artifact(ws: Workspace, depth_m: np.ndarray) -> str:
    """Depth as a content-addressed float32 .npy in metres; returns its workspace-relative path."""
    buf = io.BytesIO()
    np.save(buf, depth_m.astype(np.float32), allow_pickle=False)
    return ws.write_artifact("depth", buf.getvalue(), ".npy")


# -- backends of one worker ----------------------------------------------------------------------
@dataclass
class GeometryBackends:
    """The set-up backends of one worker: the depth backend, the ready intrinsics and gravity
    backends in list order, the floor fitter that records the floor plane, and the warnings about
    listed backends that were skipped."""

    depth: DepthBackend
    intrinsics: list[IntrinsicsBackend]
    gravity: list[GravityBackend]
    floor: FloorGravity
    warnings: list[str] = field(default_factory=list)

    @property
    def needs_rgb(self) -> bool:
        return any(b.needs_rgb for b in [self.depth, *self.intrinsics, *self.gravity])

    def all(self) -> list[Backend]:
        """Every set-up backend (the floor fitter once)."""
        out: list[Backend] = [self.depth, *self.intrinsics, *self.gravity]
        return out if any(b is self.floor for b in out) else [*out, self.floor]


def _listed_backends(config: Config, root: Any) -> list[tuple[type[Backend], Any]]:
    """(class, settings) of the depth backend and of every listed intrinsics and gravity backend that is ready."""
    from datagen.models.registry import backend_settings, get_backend

    cfg: GeometryConfig = config["geometry"]  # type: ignore[assignment]
    d = get_backend("depth", cfg.depth_backend)
    out: list[tuple[type[Backend], Any]] = [(d, backend_settings(config, d))]
    for kind, names in (("intrinsics", cfg.intrinsics_backends), ("gravity", cfg.gravity_backends)):
        for name in names:
            cls = get_backend(kind, name)
            settings = backend_settings(config, cls)
            if cls.status(settings, root).state is BackendState.ready:
                out.append((cls, settings))
    return out


def geometry_resources(config: Config) -> Resources:
    """What one geometry worker needs: the most any chosen backend needs (a GPU depth model makes the
    stage a GPU stage: one worker per GPU, the model loaded once per worker)."""
    return Resources.union(cls.resources_for(settings) for cls, settings in _listed_backends(config, None))


def load_geometry_backends(config: Config, ws: Workspace | None) -> GeometryBackends:
    """Set up the backends ``config['geometry']`` names. The depth backend must be ready (else the
    error names what is missing); a listed intrinsics or gravity backend that is not ready is skipped
    with a warning."""
    from datagen.models.gravity import FloorGravity
    from datagen.models.registry import backend_settings, get_backend

    cfg: GeometryConfig = config["geometry"]  # type: ignore[assignment]
    root = ws.root if ws is not None else None
    dcls = get_backend("depth", cfg.depth_backend)
    depth = dcls(backend_settings(config, dcls), ws)
    depth.setup(config)  # raises, naming the missing package or checkpoint
    warnings: list[str] = []
    chosen: dict[str, list] = {"intrinsics": [], "gravity": []}
    for kind, names in (("intrinsics", cfg.intrinsics_backends), ("gravity", cfg.gravity_backends)):
        for name in names:
            cls = get_backend(kind, name)
            settings = backend_settings(config, cls)
            st = cls.status(settings, root)
            if st.state is not BackendState.ready:
                warnings.append(f"{kind} backend {name!r} skipped: {st.state} ({st.detail})")
                continue
            inst = cls(settings, ws)
            inst.setup(config)
            chosen[kind].append(inst)
    if not chosen["intrinsics"]:
        raise RuntimeError(f"no intrinsics backend of geometry.intrinsics_backends = {cfg.intrinsics_backends} is "
                           f"ready: {'; '.join(warnings)}")
    if not chosen["gravity"]:
        raise RuntimeError(f"no gravity backend of geometry.gravity_backends = {cfg.gravity_backends} is ready: "
                           f"{'; '.join(warnings)}")
    floor = next((b for b in chosen["gravity"] if b.name == "floor"), None)
    if floor is None:
        floor = FloorGravity(None, ws)
        floor.setup(config)
    return GeometryBackends(depth, chosen["intrinsics"], chosen["gravity"], floor, warnings)  # type: ignore[arg-type]


# -- one batch of images --------------------------------------------------------------------------
def _check_depth(im: ImageInput, out: DepthOutput) -> DepthOutput:
    d = np.asarray(out.depth_m)
    if d.ndim != 2 or min(d.shape) < 1:
        raise RowError("bad_depth", f"{im.row['file_path']} ({im.image_id}): depth of shape {d.shape}, expected (h, w)")
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
    return DepthOutput(d, None if out.K_px is None else np.asarray(out.K_px, dtype=np.float64),
                       None if out.gravity_cam is None else np.asarray(out.gravity_cam, dtype=np.float64))


def depth_at(out: DepthOutput, size: tuple[int, int]) -> DepthOutput:
    """``out`` at the working resolution ``size`` (w, h): depth resized by nearest neighbour (no value
    blends into another), the backend's K scaled with it (pixel-centre convention)."""
    h0, w0 = out.depth_m.shape
    w, h = size
    if (w0, h0) == (w, h):
        return out
    K = None if out.K_px is None else scale_intrinsics(out.K_px, w / w0, h / h0)
    return DepthOutput(resize_nearest(out.depth_m, (w, h)), K, out.gravity_cam)


def predict_depth(backend: DepthBackend, inputs: list[ImageInput]) -> list[DepthOutput | ItemError]:
    """The images' depth, in batches of the backend's ``batch_size``, each at the image's ``work_wh`` when
    it has one; when a batched call fails, each of its images alone, so one bad image fails alone."""
    out: list[DepthOutput | ItemError] = []
    for batch in in_batches(inputs, backend.batch_size):
        out.extend(_predict_batch(backend, batch))
    return [o if isinstance(o, ItemError) or im.work_wh is None else depth_at(o, im.work_wh)
            for im, o in zip(inputs, out, strict=True)]


def _batched(call: Any, size: int, *lists: list[Any]) -> list[Any]:
    """``call(*chunks)`` over consecutive chunks of at most ``size`` items of the parallel ``lists``."""
    out: list[Any] = []
    for s in range(0, len(lists[0]), max(1, size)):
        out.extend(call(*(x[s:s + size] for x in lists)))
    return out


def _predict_batch(backend: DepthBackend, inputs: list[ImageInput]) -> list[DepthOutput | ItemError]:
    try:
        outs = backend.predict(inputs)
        if len(outs) != len(inputs):
            raise RuntimeError(f"depth backend {backend.name!r} returned {len(outs)} outputs for {len(inputs)} images")
        return [_check_depth(im, o) for im, o in zip(inputs, outs, strict=True)]
    except Exception as batch_error:  # noqa: BLE001
        if len(inputs) == 1:
            return [error_of(inputs[0].image_id, batch_error)]
    results: list[DepthOutput | ItemError] = []
    for im in inputs:
        try:
            results.append(_check_depth(im, backend.predict([im])[0]))
        except Exception as e:  # noqa: BLE001
            results.append(error_of(im.image_id, e))
    return results


def _valid_K(K: np.ndarray | None) -> bool:
    return (K is not None and np.shape(K) == (3, 3) and bool(np.all(np.isfinite(K)))
            and K[0, 0] > 0 and K[1, 1] > 0)


def _unit_or_none(g: np.ndarray | None) -> np.ndarray | None:
    if g is None:
        return None
    g = np.asarray(g, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(g)) if g.shape == (3,) else 0.0
    return g / n if n > 0 and np.isfinite(n) else None


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) between two 3-vectors."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def combine_gravity(floor: GravityOutput | None, vanishing: GravityOutput | None, min_confidence: float,
                    agree_deg: float) -> tuple[np.ndarray, str, float] | None:
    """(gravity (3,), source, confidence) from the floor and vanishing answers, or None when neither
    answers with ``min_confidence``: both within ``agree_deg`` -> their confidence-weighted mean
    (``floor+vanishing``, the larger confidence), else the more confident one."""
    answers = []
    for name, o in (("floor", floor), ("vanishing", vanishing)):
        g = _unit_or_none(o.gravity_cam) if o is not None else None
        if g is not None and o.confidence >= min_confidence:
            answers.append((name, g, float(o.confidence)))
    if not answers:
        return None
    if len(answers) == 2 and angle_deg(answers[0][1], answers[1][1]) <= agree_deg:
        (_, g1, c1), (_, g2, c2) = answers
        g = g1 * c1 + g2 * c2
        return g / np.linalg.norm(g), COMBINED, max(c1, c2)
    name, g, c = max(answers, key=lambda a: a[2])
    return g, name, c


def geometry_batch(ws: Workspace, images: list[dict[str, Any]], cfg: GeometryConfig, b: GeometryBackends,
                   seed: int) -> GroupOutput:
    """The ``geometry`` rows of a batch of images (each its images row merged with its source facts);
    a failing image becomes an error item and the others go on."""
    out = GroupOutput()
    inputs: list[ImageInput] = []
    for r in images:
        sr = r.get("superres")
        has_sr = sr is not None and sr.get("sr_artifact") is not None
        try:
            if has_sr:
                rgb = load_sr_rgb(ws, sr) if b.needs_rgb else None  # type: ignore[arg-type]
                inputs.append(ImageInput(r["image_id"], r, rgb, work_wh=(sr["sr_width"], sr["sr_height"])))  # type: ignore[index]
            else:
                inputs.append(ImageInput(r["image_id"], r, load_rgb(r) if b.needs_rgb else None))
        except Exception as e:  # noqa: BLE001
            out.errors.append(error_of(r["image_id"], e))
    depth_outs = predict_depth(b.depth, inputs) if inputs else []
    ok: list[ImageInput] = []
    for im, d in zip(inputs, depth_outs, strict=True):
        if isinstance(d, ItemError):
            out.errors.append(d)
        else:
            im.depth = d
            ok.append(im)
    n = len(ok)
    if not n:
        return out

    # Intrinsics at the original resolution, then at the working one.
    K0: list[np.ndarray | None] = [None] * n
    k_src: list[str] = [""] * n
    for backend in b.intrinsics:
        todo = [i for i in range(n) if K0[i] is None]
        if not todo:
            break
        for i, o in zip(todo, _batched(backend.estimate, backend.batch_size, [ok[i] for i in todo]), strict=True):
            if _valid_K(o.K_px) and o.confidence >= cfg.intrinsics_min_confidence:
                K0[i], k_src[i] = np.asarray(o.K_px, dtype=np.float64), backend.name
    depths = [im.depth.depth_m for im in ok]  # type: ignore[union-attr]
    K_work: list[np.ndarray | None] = []
    for im, K, d in zip(ok, K0, depths, strict=True):
        h, w = d.shape
        K_work.append(None if K is None else scale_intrinsics(K, w / im.row["width"], h / im.row["height"]))
    rngs = [rng_for(seed, im.image_id) for im in ok]

    # Gravity: walk the list; floor and vanishing form one step.
    grav: list[tuple[np.ndarray, str, float] | None] = [None] * n
    floor_out: list[GravityOutput | None] = [None] * n
    names = {g.name for g in b.gravity}
    pair_done = False
    for backend in b.gravity:
        todo = [i for i in range(n) if grav[i] is None and K_work[i] is not None]
        if not todo:
            break
        sub = ([ok[i] for i in todo], [depths[i] for i in todo], [K_work[i] for i in todo], [rngs[i] for i in todo])
        if backend.name in ("floor", "vanishing") and {"floor", "vanishing"} <= names:
            if pair_done:
                continue
            pair_done = True
            van = next(g for g in b.gravity if g.name == "vanishing")
            flo = next(g for g in b.gravity if g.name == "floor")
            v_rngs = [rng_for(seed, f"{ok[i].image_id}/vanishing") for i in todo]
            v_outs = _batched(van.estimate, van.batch_size, sub[0], sub[1], sub[2], v_rngs)
            approx = [_unit_or_none(v.gravity_cam) if v.confidence >= cfg.gravity_min_confidence else None
                      for v in v_outs]
            f_outs = flo.estimate(*sub, approx_down=approx)  # type: ignore[call-arg]
            for i, f, v in zip(todo, f_outs, v_outs, strict=True):
                floor_out[i] = f
                grav[i] = combine_gravity(f, v, cfg.gravity_min_confidence, cfg.gravity_agree_deg)
            continue
        outs = _batched(backend.estimate, backend.batch_size, *sub)
        for i, o in zip(todo, outs, strict=True):
            if backend.name == "floor":
                floor_out[i] = o
            g = _unit_or_none(o.gravity_cam)
            if g is not None and o.confidence >= cfg.gravity_min_confidence:
                grav[i] = (g, backend.name, float(o.confidence))

    for i, im in enumerate(ok):
        row = im.row
        if K_work[i] is None:
            out.errors.append(ItemError(im.image_id, "no_intrinsics", f"{row['file_path']} ({im.image_id}): no "
                                        f"intrinsics backend of {cfg.intrinsics_backends} answered (add fallback)"))
            continue
        if grav[i] is None:
            out.errors.append(ItemError(im.image_id, "no_gravity", f"{row['file_path']} ({im.image_id}): no gravity "
                                        f"backend of {cfg.gravity_backends} answered (add upright)"))
            continue
        g, g_src, _ = grav[i]  # type: ignore[misc]
        # The floor plane for the fitters: the floor answer's when it agrees with the gravity chosen,
        # else a fit centred on that gravity.
        f = floor_out[i]
        if f is None or f.floor is None or angle_deg(f.floor[0], g) > cfg.gravity_agree_deg:
            f = b.floor.fit(depths[i], K_work[i], rng_for(seed, im.image_id), approx_down=g)  # type: ignore[arg-type]
        floor_normal = floor_offset = None
        if f.floor is not None:
            floor_normal, floor_offset = [float(x) for x in f.floor[0]], float(f.floor[1])
        inliers = int(f.diagnostics["inliers"]) if "inliers" in f.diagnostics else None
        d = depths[i]
        h, w = d.shape
        out.rows.append(GeometryRow(
            image_id=im.image_id, shard=row["shard"], depth_artifact=save_depth_artifact(ws, d),
            depth_backend=cfg.depth_backend, working_width=w, working_height=h,
            working_scale=float(w / row["width"]), K_px=K_work[i].tolist(), K_source=k_src[i],  # type: ignore[union-attr]
            gravity_cam=[float(x) for x in g], gravity_source=g_src, gravity_inliers=inliers,
            floor_normal=floor_normal, floor_offset_m=floor_offset, valid_depth_share=float(np.mean(d > 0)),
        ))
    return out
