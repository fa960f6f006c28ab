"""Small annotation files and images for the ingest tests, written into a test's tmp_path."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from pycocotools import mask as mask_utils

# (image id, file name, width, height)
COCO_IMAGES = [
    (1, "000000000001.png", 64, 48),
    (2, "000000000002.png", 80, 60),
    (3, "000000000003.png", 50, 40),
]


def write_image(path: Path, width: int, height: int, seed: int, fmt: str | None = None) -> Path:
    """A small noise image, distinct per seed (so file identities differ)."""
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rng.integers(0, 255, (height, width, 3), dtype=np.uint8)).save(path, format=fmt)
    return path


def write_images(images_dir: Path, images: list[tuple[int, str, int, int]] = COCO_IMAGES) -> Path:
    for sid, name, w, h in images:
        write_image(images_dir / name, w, h, seed=sid)
    return images_dir


def write_json(path: Path, data: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def square_polygon(x: float, y: float, w: float, h: float) -> list[float]:
    return [x, y, x + w, y, x + w, y + h, x, y + h]


def rect_mask(h: int, w: int, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    m = np.zeros((h, w), dtype=np.uint8)
    m[y0:y1, x0:x1] = 1
    return m


def uncompressed_rle(m: np.ndarray) -> dict:
    """COCO's uncompressed RLE (column-major run lengths starting with a 0-run), as crowd annotations use."""
    flat = m.flatten(order="F")
    counts, cur, n = [], 0, 0
    for v in flat:
        if v != cur:
            counts.append(n)
            n, cur = 0, v
        n += 1
    counts.append(n)
    return {"counts": counts, "size": [int(m.shape[0]), int(m.shape[1])]}


def compressed_rle(m: np.ndarray) -> dict:
    r = mask_utils.encode(np.asfortranarray(m))
    return {"counts": r["counts"].decode("ascii"), "size": [int(m.shape[0]), int(m.shape[1])]}


def coco_dict() -> dict:
    """COCO-style file: polygons, compressed RLE, uncompressed crowd RLE, a box-only annotation."""
    m2 = rect_mask(60, 80, 10, 10, 30, 40)
    crowd = rect_mask(48, 64, 40, 5, 60, 25)
    return {
        "info": {"description": "test"},
        "licenses": [],
        "images": [
            {"id": sid, "file_name": name, "width": w, "height": h, "coco_url": f"http://x/train2017/{name}"}
            for sid, name, w, h in COCO_IMAGES
        ],
        "annotations": [
            {  # polygon
                "id": 101,
                "image_id": 1,
                "category_id": 1,
                "bbox": [4, 6, 20, 30],
                "area": 600.0,
                "iscrowd": 0,
                "segmentation": [square_polygon(4, 6, 20, 30)],
            },
            {  # uncompressed RLE crowd
                "id": 102,
                "image_id": 1,
                "category_id": 1,
                "bbox": [40, 5, 20, 20],
                "area": 400.0,
                "iscrowd": 1,
                "segmentation": uncompressed_rle(crowd),
            },
            {  # compressed RLE
                "id": 103,
                "image_id": 2,
                "category_id": 2,
                "bbox": [10, 10, 20, 30],
                "area": 600.0,
                "iscrowd": 0,
                "segmentation": compressed_rle(m2),
            },
            {  # two polygons of one object
                "id": 104,
                "image_id": 2,
                "category_id": 3,
                "bbox": [40, 20, 30, 30],
                "area": 500.0,
                "iscrowd": 0,
                "segmentation": [square_polygon(40, 20, 10, 10), square_polygon(55, 35, 15, 15)],
            },
            {  # box only
                "id": 105,
                "image_id": 3,
                "category_id": 3,
                "bbox": [5, 5, 20, 10],
                "area": 200.0,
                "iscrowd": 0,
            },
        ],
        "categories": [
            {"id": 1, "name": "person", "supercategory": "person"},
            {"id": 2, "name": "dining table", "supercategory": "furniture"},
            {"id": 3, "name": "couch", "supercategory": "furniture"},
        ],
    }


def lvis_dict() -> dict:
    """LVIS-style file on the same images: coco_url only, synonyms, frequency, exhaustiveness lists."""
    return {
        "images": [
            {
                "id": sid,
                "width": w,
                "height": h,
                "coco_url": f"http://images.cocodataset.org/train2017/{name}",
                "not_exhaustive_category_ids": [12] if sid == 1 else [],
                "neg_category_ids": [13, 99] if sid == 2 else [],
            }
            for sid, name, w, h in COCO_IMAGES
        ],
        "annotations": [
            # same object as coco:101 (IoU ~0.87)
            {
                "id": 201,
                "image_id": 1,
                "category_id": 11,
                "bbox": [5, 6, 19, 28],
                "area": 500.0,
                "segmentation": [square_polygon(5, 6, 19, 28)],
            },
            # same table as coco:103 (dining_table joins "dining table")
            {
                "id": 202,
                "image_id": 2,
                "category_id": 12,
                "bbox": [10, 11, 20, 29],
                "area": 580.0,
                "segmentation": [square_polygon(10, 11, 20, 29)],
            },
            # sofa (synonym couch) on coco:104
            {
                "id": 203,
                "image_id": 2,
                "category_id": 13,
                "bbox": [40, 20, 30, 30],
                "area": 900.0,
                "segmentation": [square_polygon(40, 20, 30, 30)],
            },
            # a second person on image 1 that overlaps nothing
            {
                "id": 204,
                "image_id": 1,
                "category_id": 11,
                "bbox": [30, 30, 10, 10],
                "area": 100.0,
                "segmentation": [square_polygon(30, 30, 10, 10)],
            },
            # the box-only coco:105 gets its mask from this one in the objects view
            {
                "id": 205,
                "image_id": 3,
                "category_id": 13,
                "bbox": [5, 5, 20, 10],
                "area": 200.0,
                "segmentation": [square_polygon(5, 5, 20, 10)],
            },
        ],
        "categories": [
            {"id": 11, "name": "person", "synonyms": ["person", "human"], "frequency": "f"},
            {
                "id": 12,
                "name": "dining_table",
                "synonyms": ["dining_table", "dinner_table"],
                "frequency": "c",
            },
            {"id": 13, "name": "sofa", "synonyms": ["sofa", "couch", "lounge"], "frequency": "f"},
            {"id": 14, "name": "teapot", "synonyms": ["teapot"], "frequency": "r"},
        ],
    }


def objects365_dict(images: list[tuple[int, str, int, int]]) -> dict:
    """Objects365 / V3Det style: boxes only (segmentation missing or [])."""
    return {
        "images": [{"id": sid, "file_name": name, "width": w, "height": h} for sid, name, w, h in images],
        "annotations": [
            {
                "id": 1,
                "image_id": images[0][0],
                "category_id": 5,
                "bbox": [1, 1, 10, 10],
                "area": 100,
                "iscrowd": 0,
            },
            {"id": 2, "image_id": images[0][0], "category_id": 6, "bbox": [2.5, 3, 5, 4], "segmentation": []},
            {"id": 3, "image_id": images[1][0], "category_id": 5, "bbox": [0, 0, 8, 9], "iscrowd": 0},
        ],
        "categories": [{"id": 5, "name": "Person"}, {"id": 6, "name": "Sneakers"}],
    }


def omni3d_dict(images: list[tuple[int, str, int, int]]) -> dict:
    K = [[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]]
    R = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    anns = []
    for j, (sid, _, w, _h) in enumerate(images):
        anns.append(
            {
                "id": 1000 + j,
                "image_id": sid,
                "category_id": 1,
                "category_name": "chair",
                "bbox2D_tight": [2.0, 3.0, 20.0, 25.0],
                "bbox2D_proj": [1.0, 2.0, 21.0, 26.0],
                "bbox2D_trunc": [1.0, 2.0, 21.0, 26.0],
                "center_cam": [0.1, 0.2, 3.0],
                "dimensions": [0.5, 0.9, 0.6],
                "R_cam": R,
                "bbox3D_cam": [[0.0, 0.0, 0.0]] * 8,
                "valid3D": True,
                "visibility": 0.9,
                "truncation": 0.0,
                "behind_camera": False,
            }
        )
        anns.append(
            {
                "id": 2000 + j,
                "image_id": sid,
                "category_id": 2,
                "category_name": "table",
                "bbox2D_tight": [-1, -1, -1, -1],
                "bbox2D_proj": [5.0, 5.0, float(w) + 30, 30.0],
                "bbox2D_trunc": [5.0, 5.0, float(w), 30.0],
                "center_cam": [0.0, 0.3, 4.0],
                "dimensions": [1.2, 0.7, 0.8],
                "R_cam": R,
                "valid3D": True,
                "visibility": -1,
                "truncation": -1,
                "behind_camera": False,
            }
        )
    return {
        "info": {"id": 1, "name": "test"},
        "images": [
            {
                "id": sid,
                "dataset_id": 1,
                "file_path": name,
                "width": w,
                "height": h,
                "K": K,
                "gravity_cam": [0.0, 2.0, 0.0],
                "src_90_rotate": 0,
                "src_flagged": False,
            }
            for sid, name, w, h in images
        ],
        "annotations": anns,
        "categories": [{"id": 1, "name": "chair"}, {"id": 2, "name": "table"}],
    }
