"""Tests for training.dataset / training.prompts on a tiny hand-written Omni3D-format export."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image
from pycocotools import mask as mask_utils
from torch.utils.data import DataLoader

from datagen.geometry import box_corners, canonicalize, project_boxes, rot_y, to_10d
from training.dataset import Omni3DExportDataset, collate, load_depth_mm_npz
from training.encoding import decode_boxes
from training.prompts import decode_segmentation, jitter_boxes, prompt_rng

W1, H1 = 64, 48
W2, H2 = 40, 30
K1 = [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
K2 = [[50.0, 0.0, 19.5], [0.0, 50.0, 14.5], [0.0, 0.0, 1.0]]
NONE3 = [-1, -1, -1]
NONE4 = [-1, -1, -1, -1]


def _l_mask() -> np.ndarray:
    """An L-shaped mask in image 1: points sampled in its bounding box would often miss it."""
    m = np.zeros((H1, W1), dtype=bool)
    m[10:30, 8:12] = True
    m[26:30, 8:40] = True
    return m


def _small_mask() -> np.ndarray:
    m = np.zeros((H1, W1), dtype=bool)
    m[2:6, 50:60] = True
    m[3, 55] = False
    return m


def _rle_compressed(m: np.ndarray) -> dict[str, Any]:
    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    return {"size": [int(x) for x in rle["size"]], "counts": rle["counts"].decode("ascii")}


def _rle_uncompressed(m: np.ndarray) -> dict[str, Any]:
    flat = m.flatten(order="F").astype(np.int64)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat[0] == 1:
        runs = [0, *runs]
    return {"size": list(m.shape), "counts": runs}


def _ann(
    ann_id: int,
    image_id: int,
    cat: int,
    name: str,
    K: list[list[float]],
    size: tuple[int, int],
    center: list[float] | None,
    dims: list[float] | None,
    yaw: float,
    valid3d: bool = True,
    ignore3d: int = 0,
    tight: list[float] | None = None,
    segmentation: dict[str, Any] | None = None,
) -> dict[str, Any]:
    a: dict[str, Any] = {
        "id": ann_id,
        "image_id": image_id,
        "category_id": cat,
        "category_name": name,
        "valid3D": valid3d,
        "ignore3D": ignore3d,
        "ignore_reasons": ["human_rejected"] if ignore3d else [],
        "behind_camera": False,
        "visibility": -1,
        "truncation": -1,
        "segmentation_pts": -1,
        "lidar_pts": -1,
        "depth_error": -1,
        "human_quality": -1,
        "source_model": "test",
    }
    if center is None or dims is None:
        a.update(center_cam=NONE3, dimensions=NONE3, R_cam=[NONE3] * 3, bbox3D_cam=[NONE3] * 8)
        a.update(bbox2D_proj=NONE4, bbox2D_trunc=NONE4)
    else:
        R = rot_y(yaw)
        pb = project_boxes(np.array([center]), np.array([dims]), R[None], np.array(K), image_size=size)
        a.update(
            center_cam=center,
            dimensions=dims,
            R_cam=R.tolist(),
            bbox3D_cam=box_corners(np.array(center), np.array(dims), R).tolist(),
            bbox2D_proj=pb.unclipped_xyxy[0].tolist(),
            bbox2D_trunc=pb.clipped_xyxy[0].tolist(),
        )
    a["bbox2D_tight"] = tight if tight is not None else NONE4
    if segmentation is not None:
        a["segmentation"] = segmentation
    return a


def write_export(root: Path) -> Path:
    """Two images (PNG), one with a depth npz (uint16 mm), three categories, six annotations."""
    export = root / "export"
    (export / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    img1 = rng.integers(0, 256, (H1, W1, 3), dtype=np.uint8)
    img2 = rng.integers(0, 256, (H2, W2, 3), dtype=np.uint8)
    Image.fromarray(img1).save(export / "images" / "a.png")
    elsewhere = root / "elsewhere"
    elsewhere.mkdir()
    Image.fromarray(img2).save(elsewhere / "b.png")  # referenced by an absolute path
    depth_mm = rng.integers(500, 8000, (H1, W1)).astype(np.uint16)
    depth_mm[:5, :5] = 0  # no measurement
    (export / "depth" / "train").mkdir(parents=True)
    np.savez_compressed(export / "depth" / "train" / "3_11.npz", depth=depth_mm)

    anns = [
        _ann(1, 11, 1, "chair", K1, (W1, H1), [0.2, 0.1, 3.0], [0.5, 0.9, 0.6], 0.3, tight=[8, 10, 39, 29],
             segmentation=_rle_compressed(_l_mask())),
        _ann(2, 11, 1, "chair", K1, (W1, H1), [-0.5, 0.2, 4.0], [0.8, 0.9, 0.6], -2.0, ignore3d=1,
             tight=[5, 5, 20, 30]),
        _ann(3, 11, 2, "lamp", K1, (W1, H1), None, None, 0.0, valid3d=False, ignore3d=1, tight=[50, 2, 59, 5],
             segmentation=_rle_uncompressed(_small_mask())),
        _ann(4, 12, 2, "lamp", K2, (W2, H2), [0.1, -0.1, 2.5], [0.3, 0.6, 0.4], 1.0, tight=[10, 3, 25, 20]),
        _ann(5, 12, 3, "cup", K2, (W2, H2), [0.3, 0.2, 2.0], [0.9, 0.3, 0.2], 2.5, tight=[20, 12, 35, 25]),
        _ann(6, 12, 3, "cup", K2, (W2, H2), [-0.3, 0.1, 3.0], [0.2, 0.3, 0.25], -0.4),  # no tight box
    ]  # fmt: skip
    images = [
        {"id": 11, "dataset_id": 3, "file_path": "images/a.png", "width": W1, "height": H1, "K": K1,
         "src_90_rotate": 0, "src_flagged": False, "datagen_id": "coco:1"},
        {"id": 12, "dataset_id": 3, "file_path": str(elsewhere / "b.png"), "width": W2, "height": H2, "K": K2,
         "src_90_rotate": 0, "src_flagged": False, "datagen_id": "coco:2"},
    ]  # fmt: skip
    data = {
        "info": {"id": 3, "source": "test", "split": "train"},
        "images": images,
        "categories": [{"id": 1, "name": "chair"}, {"id": 2, "name": "lamp"}, {"id": 3, "name": "cup"}],
        "annotations": anns,
    }
    (export / "train.json").write_text(json.dumps(data))
    np.save(root / "img1.npy", img1)
    np.save(root / "img2.npy", img2)
    np.save(root / "depth1_mm.npy", depth_mm)
    return export


@pytest.fixture()
def export(tmp_path: Path) -> Path:
    return write_export(tmp_path)


def test_lengths_in_both_modes(export: Path) -> None:
    assert len(Omni3DExportDataset(export, "train")) == 2
    ds = Omni3DExportDataset(export, "train", mode="prompt")
    # (image, category) pairs: image 11 has chair, lamp; image 12 has lamp, cup.
    assert len(ds) == 4
    pairs = [(ds[i]["image_id"], ds[i]["category_id"]) for i in range(len(ds))]
    assert sorted(pairs) == [(11, 1), (11, 2), (12, 2), (12, 3)]


def test_image_item_shapes_and_values(export: Path) -> None:
    ds = Omni3DExportDataset(export, "train")
    it = ds[0]
    assert it["image_id"] == 11 and it["dataset_id"] == 3
    assert it["image"].dtype == torch.uint8 and it["image"].shape == (3, H1, W1)
    np.testing.assert_array_equal(it["image"].permute(1, 2, 0).numpy(), np.load(export.parent / "img1.npy"))
    assert it["K"].dtype == torch.float32 and it["K"].shape == (3, 3)
    np.testing.assert_allclose(it["K"].numpy(), K1)
    n = 3
    shapes = {
        "boxes2d": (n, 4), "boxes3d": (n, 10), "center_cam": (n, 3), "dimensions": (n, 3), "R_cam": (n, 3, 3),
        "targets3d": (n, 12), "category_ids": (n,), "ignore": (n,), "valid3d": (n,), "annotation_ids": (n,),
    }  # fmt: skip
    for k, s in shapes.items():
        assert tuple(it[k].shape) == s, k
    assert it["ignore"].dtype == torch.bool
    assert it["category_ids"].tolist() == [1, 1, 2]
    assert it["annotation_ids"].tolist() == [1, 2, 3]
    # boxes3d is the 10-D form (center, W, H, L, quaternion) of the exported box.
    np.testing.assert_allclose(
        it["boxes3d"][0].numpy(), to_10d(np.array([0.2, 0.1, 3.0]), np.array([0.5, 0.9, 0.6]), rot_y(0.3)), atol=1e-6
    )
    it2 = ds[1]
    assert it2["image"].shape == (3, H2, W2)
    np.testing.assert_array_equal(it2["image"].permute(1, 2, 0).numpy(), np.load(export.parent / "img2.npy"))


def test_ignore_flags_from_ignore3d_and_valid3d(export: Path) -> None:
    ds = Omni3DExportDataset(export, "train")
    a, b = ds[0], ds[1]
    # ann 1 kept; ann 2 ignore3D=1; ann 3 valid3D=false (and ignore3D=1).
    assert a["ignore"].tolist() == [False, True, True]
    assert a["valid3d"].tolist() == [True, True, False]
    assert b["ignore"].tolist() == [False, False, False]
    # The row without a 3D box holds a harmless placeholder, not -1s or NaNs.
    assert torch.isfinite(a["boxes3d"]).all() and torch.isfinite(a["targets3d"]).all()
    assert a["targets3d"][2].abs().sum() == 0


def test_ignore_when_valid3d_true_but_box_unusable(tmp_path: Path) -> None:
    export = write_export(tmp_path)
    data = json.loads((export / "train.json").read_text())
    data["annotations"][0]["center_cam"] = [0.0, 0.0, -2.0]  # behind the camera
    data["annotations"][3]["valid3D"] = -1  # unknown is not valid
    (export / "train.json").write_text(json.dumps(data))
    ds = Omni3DExportDataset(export, "train")
    assert ds[0]["ignore"].tolist() == [True, True, True]
    assert ds[1]["ignore"].tolist() == [True, False, False]


def test_depth_in_metres(export: Path) -> None:
    ds = Omni3DExportDataset(export, "train")
    d = ds[0]["depth"]
    assert d is not None and d.dtype == torch.float32 and d.shape == (H1, W1)
    mm = np.load(export.parent / "depth1_mm.npy")
    np.testing.assert_allclose(d.numpy(), mm / 1000.0, rtol=1e-6)
    assert (d[:5, :5] == 0).all()
    assert ds[1]["depth"] is None  # no npz for image 12
    assert Omni3DExportDataset(export, "train", load_depth=False)[0]["depth"] is None


def test_float_depth_npz(tmp_path: Path) -> None:
    p = tmp_path / "d.npz"
    np.savez(p, depth=np.array([[1500.0, 0.0], [np.nan, -3.0]], dtype=np.float32))
    np.testing.assert_array_equal(load_depth_mm_npz(p), np.array([[1.5, 0.0], [0.0, 0.0]], dtype=np.float32))


def test_2d_box_falls_back_to_projected(export: Path) -> None:
    it = Omni3DExportDataset(export, "train")[1]
    np.testing.assert_allclose(it["boxes2d"][0].numpy(), [10, 3, 25, 20])
    data = json.loads((export / "train.json").read_text())
    trunc = data["annotations"][5]["bbox2D_trunc"]
    np.testing.assert_allclose(it["boxes2d"][2].numpy(), trunc, rtol=1e-6)


def test_targets_decode_to_canonical_boxes(export: Path) -> None:
    for it in Omni3DExportDataset(export, "train"):
        v = it["valid3d"].numpy()
        c, d, R = decode_boxes(
            it["targets3d"].double().numpy()[v], it["boxes2d"].double().numpy()[v], it["K"].double().numpy()
        )
        dc, Rc = canonicalize(it["dimensions"].double().numpy()[v], it["R_cam"].double().numpy()[v])
        np.testing.assert_allclose(c, it["center_cam"].double().numpy()[v], atol=1e-5)
        np.testing.assert_allclose(d, dc, rtol=1e-5)
        np.testing.assert_allclose(R, Rc, atol=1e-5)
    # ann 5 has W > L: its target is the swapped, canonical box.
    it = Omni3DExportDataset(export, "train")[1]
    _, d, _ = decode_boxes(it["targets3d"][1:2], it["boxes2d"][1:2], it["K"])
    np.testing.assert_allclose(d.numpy()[0], [0.2, 0.3, 0.9], rtol=1e-5)


def test_prompt_entries_hold_only_their_category(export: Path) -> None:
    ds = Omni3DExportDataset(export, "train", mode="prompt")
    by_pair = {(it["image_id"], it["category_id"]): it for it in ds}
    assert by_pair[(11, 1)]["text"] == "chair" and by_pair[(11, 1)]["annotation_ids"].tolist() == [1, 2]
    assert by_pair[(11, 2)]["text"] == "lamp" and by_pair[(11, 2)]["annotation_ids"].tolist() == [3]
    assert by_pair[(12, 3)]["text"] == "cup" and by_pair[(12, 3)]["annotation_ids"].tolist() == [5, 6]
    for (_, cat), it in by_pair.items():
        assert (it["category_ids"] == cat).all()
        assert it["prompt_type"] == "text"
        assert it["image"].shape[0] == 3 and it["targets3d"].shape == (len(it["category_ids"]), 12)
    assert by_pair[(11, 2)]["depth"] is not None and by_pair[(12, 2)]["depth"] is None


def test_point_prompts_inside_mask_or_box(export: Path) -> None:
    ds = Omni3DExportDataset(export, "train", mode="prompt", prompt="point", num_points=64)
    by_pair = {(it["image_id"], it["category_id"]): it for it in ds}
    chair = by_pair[(11, 1)]
    pts, labels = chair["prompt_points"].numpy(), chair["prompt_labels"].numpy()
    assert pts.shape == (2, 64, 2) and labels.shape == (2, 64) and (labels == 1).all()
    # ann 1 has an (L-shaped) mask: every point is a pixel of it.
    u, v = np.rint(pts[0, :, 0]).astype(int), np.rint(pts[0, :, 1]).astype(int)
    assert _l_mask()[v, u].all()
    # ann 2 has no mask: points are inside its 2D box.
    b = chair["boxes2d"][1].numpy()
    assert np.all((pts[1] >= b[:2]) & (pts[1] <= b[2:]))
    # ann 3's mask is an uncompressed RLE.
    lamp = by_pair[(11, 2)]["prompt_points"].numpy()[0]
    assert _small_mask()[np.rint(lamp[:, 1]).astype(int), np.rint(lamp[:, 0]).astype(int)].all()
    assert chair["prompt_target"] == 0  # the only non-ignored chair
    assert by_pair[(12, 3)]["prompt_target"] in (0, 1)


def test_box_prompts_jitter_inside_image(export: Path) -> None:
    ds = Omni3DExportDataset(export, "train", mode="prompt", prompt="box")
    for it in ds:
        pb, gt = it["prompt_boxes"].numpy(), it["boxes2d"].numpy()
        assert pb.shape == gt.shape
        w, h = it["image"].shape[-1], it["image"].shape[-2]
        assert np.all(pb[:, 2:] >= pb[:, :2]) and np.all(pb >= 0) and np.all(pb[:, [0, 2]] <= w - 1)
        assert np.all(pb[:, [1, 3]] <= h - 1)
        assert np.all(np.abs(pb - gt) <= 4 * 20.0)  # std is capped at 20 px
        assert not np.allclose(pb, gt)


def test_prompts_deterministic_with_seed(export: Path) -> None:
    def draw(seed: int, epoch: int = 0, kind: str = "point") -> list[np.ndarray]:
        ds = Omni3DExportDataset(export, "train", mode="prompt", prompt=kind, seed=seed, num_points=4)  # type: ignore[arg-type]
        ds.set_epoch(epoch)
        key = "prompt_points" if kind == "point" else "prompt_boxes"
        # Reverse order: an item must not depend on which items were read before it.
        return [ds[i][key].numpy() for i in reversed(range(len(ds)))]

    for kind in ("point", "box"):
        a, b, c, e = draw(0, kind=kind), draw(0, kind=kind), draw(1, kind=kind), draw(0, 1, kind=kind)
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
        assert not all(np.array_equal(x, y) for x, y in zip(a, e, strict=True))


def test_dataloader_with_collate(export: Path) -> None:
    ds = Omni3DExportDataset(export, "train", mode="prompt", prompt="point", num_points=3)
    batches = list(DataLoader(ds, batch_size=3, shuffle=False, collate_fn=collate))
    assert [len(b["text"]) for b in batches] == [3, 1]
    b = batches[0]
    assert b["image"].shape == (3, 3, H1, W1) and b["image"].dtype == torch.uint8
    assert b["image_sizes"].tolist()[2] == [H2, W2]
    assert b["K"].shape == (3, 3, 3)
    assert b["depth"].shape == (3, H1, W1) and b["has_depth"].tolist() == [True, True, False]
    n_max = int(b["num_boxes"].max())
    assert b["boxes2d"].shape == (3, n_max, 4) and b["targets3d"].shape == (3, n_max, 12)
    assert b["R_cam"].shape == (3, n_max, 3, 3) and b["prompt_points"].shape == (3, n_max, 3, 2)
    assert b["num_boxes"].tolist() == [2, 1, 1]
    assert b["box_mask"].tolist() == [[True, True], [True, False], [True, False]]
    assert b["ignore"][1, 1] and b["category_ids"][1, 1] == -1 and (b["prompt_labels"][1, 1] == -1).all()
    assert b["image_id"].tolist() == [11, 11, 12] and b["category_id"].dtype == torch.int64
    # Image mode too; with no depth anywhere, depth is None.
    ds_img = Omni3DExportDataset(export, "train", load_depth=False)
    (bi,) = list(DataLoader(ds_img, batch_size=2, collate_fn=collate))
    assert bi["depth"] is None and bi["boxes3d"].shape == (2, 3, 10) and bi["ignore"].shape == (2, 3)
    # Padding of the 2-instance image is ignored.
    assert bi["ignore"][1].tolist() == [False, False, False] and bi["box_mask"].all()


def test_transform_runs_before_targets(export: Path) -> None:
    def push_back(item: dict[str, Any]) -> dict[str, Any]:
        item["center_cam"] = item["center_cam"] * 2.0
        return item

    plain = Omni3DExportDataset(export, "train")[1]
    moved = Omni3DExportDataset(export, "train", transform=push_back)[1]
    np.testing.assert_allclose(moved["boxes3d"][:, :3].numpy(), 2 * plain["boxes3d"][:, :3].numpy(), rtol=1e-6)
    np.testing.assert_allclose(
        moved["targets3d"][:, 2].numpy(), plain["targets3d"][:, 2].numpy() + 2 * np.log(2), rtol=1e-5
    )


def test_bad_arguments_and_size_mismatch(export: Path) -> None:
    with pytest.raises(ValueError):
        Omni3DExportDataset(export, "train", mode="boxes")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Omni3DExportDataset(export, "train", prompt="mask")  # type: ignore[arg-type]
    data = json.loads((export / "train.json").read_text())
    data["images"][0]["width"] = W1 + 1
    (export / "train.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="K and the boxes"):
        Omni3DExportDataset(export, "train")[0]


def test_prompt_helpers() -> None:
    rng = prompt_rng(0, 11, 1)
    boxes = np.array([[10.0, 10.0, 20.0, 30.0], [np.nan] * 4])
    j = jitter_boxes(boxes, rng, (64, 48))
    assert np.all(np.isfinite(j[0])) and np.all(np.isnan(j[1]))
    assert np.array_equal(prompt_rng(5, -3, 2**40).integers(0, 1000, 5), prompt_rng(5, -3, 2**40).integers(0, 1000, 5))
    assert decode_segmentation(None, 4, 4) is None
    poly = [[1.0, 1.0, 6.0, 1.0, 6.0, 6.0, 1.0, 6.0]]
    m = decode_segmentation(poly, 8, 8)
    assert m is not None and m.shape == (8, 8) and m[3, 3] and not m[7, 7]
