"""Omni3D's category names: the unified label space of its JSON files, and the 50 it evaluates.

The builtin size priors (``builtin_priors.json``) hold an entry, or a synonym of one, for every name
here except the ignore label; ``tests/test_priors.py`` checks that through the lookup the size
filters and ``prior_fit`` use.

Sources:

- ``OMNI3D_CATEGORIES``: the 98 names of Omni3D's label space in category-id order 0..97, as the
  ``categories`` of Omni3D's JSON files number them (Omni3D ships them only in its JSON files, not in
  its code). Taken from 3D-MOOD's copy of that map (github.com/cvg/3D-MOOD,
  ``opendet3d/data/datasets/omni3d/omni3d_classes.py``, ``omni3d_class_map``); the WildDet3D paper
  gives the same count ("Omni3D's 98 categories"). Its 50 evaluated names and the 22 novel names of
  Omni3D-based evaluations ('monitor', 'bag', ..., 'tram') are all in it.
- ``OMNI3D_EVAL_CATEGORIES``: the 50 Cube R-CNN trains and evaluates on
  (github.com/facebookresearch/omni3d, ``cubercnn/data/builtin.py``).

The names are as the files spell them ('night stand', 'soundsystem'; both 'fire place' and
'fireplace' occur, ids 93 and 97). ``category_id`` in a workspace is the name normalized
(``datagen.ingest.categories.normalize_name``), and these are already normal.
"""

from __future__ import annotations

__all__ = ["OMNI3D_CATEGORIES", "OMNI3D_EVAL_CATEGORIES", "OMNI3D_IGNORE_LABELS"]

OMNI3D_CATEGORIES: tuple[str, ...] = (
    # 0-13: KITTI and nuScenes (outdoor)
    "pedestrian", "car", "dontcare", "cyclist", "van", "truck", "tram", "person", "traffic cone", "barrier",
    "motorcycle", "bicycle", "bus", "trailer",
    # 14-49
    "books", "bottle", "camera", "cereal box", "chair", "cup", "laptop", "shoes", "towel", "blinds", "window",
    "lamp", "shelves", "mirror", "sink", "cabinet", "bathtub", "door", "toilet", "desk", "box", "bookcase",
    "picture", "table", "counter", "bed", "night stand", "dresser", "pillow", "sofa", "television", "floor mat",
    "curtain", "clothes", "stationery", "refrigerator",
    # 50-97
    "board", "kitchen pan", "bin", "stove", "microwave", "plates", "bowl", "oven", "vase", "faucet", "tissues",
    "machine", "printer", "monitor", "podium", "cart", "projector", "electronics", "computer", "air conditioner",
    "drawers", "coffee maker", "toaster", "potted plant", "painting", "bag", "tray", "keyboard", "blanket", "rack",
    "phone", "mouse", "fire extinguisher", "toys", "ladder", "fan", "glass", "clock", "toilet paper", "closet",
    "fume hood", "utensils", "soundsystem", "fire place", "shower curtain", "remote", "pen", "fireplace",
)

OMNI3D_EVAL_CATEGORIES: tuple[str, ...] = (
    "chair", "table", "cabinet", "car", "lamp", "books", "sofa", "pedestrian", "picture", "window", "pillow",
    "truck", "door", "blinds", "sink", "shelves", "television", "shoes", "cup", "bottle", "bookcase", "laptop",
    "desk", "cereal box", "floor mat", "traffic cone", "mirror", "barrier", "counter", "camera", "bicycle",
    "toilet", "bus", "bed", "refrigerator", "trailer", "box", "oven", "clothes", "van", "towel", "motorcycle",
    "night stand", "stove", "machine", "stationery", "bathtub", "cyclist", "curtain", "bin",
)

# Labels of regions, not of a kind of object: KITTI's DontCare marks unlabeled objects of any size,
# so no size range describes it and the builtin file gives it none.
OMNI3D_IGNORE_LABELS: tuple[str, ...] = ("dontcare",)
