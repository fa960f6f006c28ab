"""Ingest of COCO-format files: rows, masks, LVIS on the same images, box-only sources, re-ingest,
shards, crash recovery."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from datagen.ingest import decode_mask, ingest_coco, normalize_name
from datagen.ingest.images import file_key
from datagen.store import Workspace
from tests.ingest_fixtures import (
    COCO_IMAGES,
    coco_dict,
    lvis_dict,
    objects365_dict,
    rect_mask,
    write_images,
    write_json,
)


def rows(ws: Workspace, table: str) -> list[dict]:
    return ws.read(table).to_pylist()


def by(rows_: list[dict], key: str) -> dict:
    return {r[key]: r for r in rows_}


def data_parts(ws: Workspace) -> list[Path]:
    return sorted(
        p for d in ws.tables_dir.iterdir() for p in d.glob("*.parquet") if p.name != "_schema.parquet"
    )


@pytest.fixture()
def coco_setup(tmp_path: Path) -> tuple[Workspace, Path, Path, Path]:
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images")
    return (
        ws,
        images,
        write_json(tmp_path / "coco.json", coco_dict()),
        write_json(tmp_path / "lvis.json", lvis_dict()),
    )


def test_normalize_name() -> None:
    assert normalize_name("  Dining_Table ") == "dining table"
    assert normalize_name("traffic   light") == "traffic light"


def test_coco_rows_and_masks(coco_setup) -> None:
    ws, images, coco, _ = coco_setup
    report = ingest_coco(ws, coco, images, "coco")
    assert report.committed and report.errors == [] and report.rows_skipped == 0
    assert (report.images_added, report.annotations_added, report.annotations_linked) == (3, 5, 0)
    assert report.seconds > 0 and report.peak_rss_mb > 0

    imgs = by(rows(ws, "images"), "image_id")
    assert set(imgs) == {"coco:1", "coco:2", "coco:3"}
    for sid, name, w, h in COCO_IMAGES:
        r = imgs[f"coco:{sid}"]
        assert (r["width"], r["height"]) == (w, h)
        assert r["file_path"] == str((images / name).resolve())
        assert r["file_key"] == file_key(str(images / name))
        assert r["ingest_batch"] == report.batch
        assert r["shard"] == 0

    anns = by(rows(ws, "annotations"), "annotation_id")
    assert set(anns) == {f"coco:{i}" for i in range(101, 106)}
    a = anns["coco:101"]
    # COCO [x, y, w, h] in pixel-corner coordinates -> XYXY with pixel centres at integers (-0.5)
    assert a["bbox_xyxy"] == [3.5, 5.5, 23.5, 35.5]
    assert (a["image_id"], a["category_id"], a["source_annotation_id"], a["iscrowd"]) == (
        "coco:1",
        "person",
        "101",
        False,
    )
    assert a["area"] == 600.0 and a["link_to"] is None and a["ingest_batch"] == report.batch

    # polygon: equal to pycocotools' own rasterisation
    poly = coco_dict()["annotations"][0]["segmentation"]
    expected = mask_utils.decode(mask_utils.merge(mask_utils.frPyObjects(poly, 48, 64))).astype(bool)
    assert np.array_equal(decode_mask(a["mask_rle"], 48, 64), expected)
    # uncompressed RLE (crowd) and compressed RLE decode to the masks they were made from
    crowd = anns["coco:102"]
    assert crowd["iscrowd"] is True
    assert np.array_equal(
        decode_mask(crowd["mask_rle"], 48, 64), rect_mask(48, 64, 40, 5, 60, 25).astype(bool)
    )
    assert np.array_equal(
        decode_mask(anns["coco:103"]["mask_rle"], 60, 80), rect_mask(60, 80, 10, 10, 30, 40).astype(bool)
    )
    # two polygons merged into one mask
    m104 = decode_mask(anns["coco:104"]["mask_rle"], 60, 80)
    assert m104[25, 45] and m104[40, 60] and not m104[30, 60]
    assert anns["coco:105"]["mask_rle"] is None

    cats = by(rows(ws, "category_sources"), "source_category_id")
    assert {c["category_id"] for c in cats.values()} == {"person", "dining table", "couch"}
    srcs = rows(ws, "image_sources")
    assert {(s["image_id"], s["source"], s["split"]) for s in srcs} == {
        (f"coco:{i}", "coco", "train") for i in (1, 2, 3)
    }
    batches = rows(ws, "ingest_batches")
    assert [(b["ingest_batch"], b["images_added"], b["annotations_added"]) for b in batches] == [
        (report.batch, 3, 5)
    ]
    # crowd regions stay 2D-only: not among the objects later stages lift
    objs = {r["annotation_id"] for r in ws.query("SELECT annotation_id FROM objects").to_pylist()}
    assert objs == {"coco:101", "coco:103", "coco:104", "coco:105"}
    assert list(ws.tmp_dir.iterdir()) == []


def test_lvis_shares_images_links_and_merges_vocabulary(coco_setup) -> None:
    ws, images, coco, lvis = coco_setup
    ingest_coco(ws, coco, images, "coco")
    report = ingest_coco(ws, lvis, images, "lvis")
    assert report.committed and report.rows_skipped == 0
    assert (report.images_added, report.image_sources_added, report.annotations_added) == (0, 3, 5)
    assert report.annotations_linked == 4

    assert len(rows(ws, "images")) == 3  # one image row per file
    srcs = {(s["image_id"], s["source"]): s for s in rows(ws, "image_sources")}
    assert len(srcs) == 6
    assert srcs[("coco:1", "lvis")]["file_name"] == "000000000001.png"
    assert srcs[("coco:1", "lvis")]["not_exhaustive_category_ids"] == ["dining table"]
    assert srcs[("coco:2", "lvis")]["neg_category_ids"] == ["couch"]  # unknown id 99 dropped

    anns = by(rows(ws, "annotations"), "annotation_id")
    assert anns["lvis:201"]["image_id"] == "coco:1" and anns["lvis:201"]["link_to"] == "coco:101"
    assert anns["lvis:202"]["category_id"] == "dining table" and anns["lvis:202"]["link_to"] == "coco:103"
    assert anns["lvis:203"]["category_id"] == "couch" and anns["lvis:203"]["link_to"] == "coco:104"
    assert anns["lvis:204"]["link_to"] is None
    assert anns["lvis:205"]["link_to"] == "coco:105"

    cats = by(ws.query("SELECT * FROM categories").to_pylist(), "category_id")
    assert set(cats) == {"person", "dining table", "couch", "teapot"}
    assert sorted(s["source"] + ":" + s["id"] for s in cats["dining table"]["source_ids"]) == [
        "coco:2",
        "lvis:12",
    ]
    assert sorted(s["source"] + ":" + s["id"] for s in cats["couch"]["source_ids"]) == ["coco:3", "lvis:13"]
    assert "sofa" in cats["couch"]["synonyms"] and "dinner table" in cats["dining table"]["synonyms"]
    assert cats["teapot"]["frequency"] == "r" and cats["couch"]["frequency"] == "f"

    objs = by(ws.query("SELECT * FROM objects").to_pylist(), "annotation_id")
    assert set(objs) == {"coco:101", "coco:103", "coco:104", "coco:105", "lvis:204"}
    assert objs["coco:101"]["linked_ids"] == ["lvis:201"]
    assert objs["lvis:204"]["linked_ids"] == []
    # the box-only COCO object takes the linked LVIS mask
    m = decode_mask(objs["coco:105"]["mask_rle"], 40, 50)
    assert m[10, 10] and not m[30, 30]


def test_vocabulary_merges_in_either_order(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws")
    images = write_images(tmp_path / "images")
    ingest_coco(ws, write_json(tmp_path / "lvis.json", lvis_dict()), images, "lvis")
    ingest_coco(ws, write_json(tmp_path / "coco.json", coco_dict()), images, "coco")
    ids = {(r["source"], r["source_category_id"]): r["category_id"] for r in rows(ws, "category_sources")}
    # LVIS came first: its "sofa" is the key, COCO "couch" (a synonym of it) joins it
    assert ids[("lvis", "13")] == ids[("coco", "3")] == "sofa"
    assert ids[("lvis", "12")] == ids[("coco", "2")] == "dining table"
    anns = by(rows(ws, "annotations"), "annotation_id")
    assert anns["coco:104"]["link_to"] == "lvis:203"
    # the image ids are LVIS's now: the first source to ingest a file names it
    assert {r["image_id"] for r in rows(ws, "images")} == {"lvis:1", "lvis:2", "lvis:3"}


def test_box_only_source_and_shards(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws", overrides=["workspace.shard_size=2"])
    images = write_images(tmp_path / "images")
    r1 = ingest_coco(ws, write_json(tmp_path / "coco.json", coco_dict()), images, "coco")
    shards = {r["image_id"]: r["shard"] for r in rows(ws, "images")}
    assert shards == {"coco:1": 0, "coco:2": 0, "coco:3": 1}

    o365_images = [(7001, "o365/a.jpg", 32, 24), (7002, "o365/b.jpg", 40, 30), (7003, "o365/c.jpg", 20, 20)]
    write_images(tmp_path / "images", o365_images)
    r2 = ingest_coco(
        ws, write_json(tmp_path / "o365.json", objects365_dict(o365_images)), images, "objects365"
    )
    assert r2.committed and r2.rows_skipped == 0 and (r2.images_added, r2.annotations_added) == (3, 3)
    imgs = by(rows(ws, "images"), "image_id")
    # new images start a new shard after the last one and never join an existing shard
    assert [imgs[f"objects365:{i}"]["shard"] for i in (7001, 7002, 7003)] == [2, 2, 3]
    assert imgs["objects365:7001"]["ingest_batch"] == r2.batch and imgs["coco:1"]["ingest_batch"] == r1.batch
    anns = by(rows(ws, "annotations"), "annotation_id")
    o = [a for k, a in anns.items() if k.startswith("objects365:")]
    assert all(a["mask_rle"] is None for a in o)
    assert anns["objects365:2"]["bbox_xyxy"] == [2.0, 2.5, 7.0, 6.5] and anns["objects365:2"]["area"] == 20.0
    assert anns["objects365:1"]["category_id"] == "person"  # "Person" joins COCO's "person"
    assert anns["objects365:1"]["shard"] == 2 and anns["objects365:3"]["shard"] == 2
    assert {a["category_id"] for a in o} == {"person", "sneakers"}


def test_reingest_adds_nothing(coco_setup) -> None:
    ws, images, coco, lvis = coco_setup
    ingest_coco(ws, coco, images, "coco")
    ingest_coco(ws, lvis, images, "lvis")
    before = {t: len(rows(ws, t)) for t in ("images", "image_sources", "annotations", "category_sources")}
    parts = data_parts(ws)
    for path, source in ((coco, "coco"), (lvis, "lvis")):
        again = ingest_coco(ws, path, images, source)
        assert again.batch is None and not again.committed
        assert (again.images_added, again.annotations_added, again.image_sources_added) == (0, 0, 0)
    assert {t: len(rows(ws, t)) for t in before} == before
    assert data_parts(ws) == parts
    assert len(rows(ws, "ingest_batches")) == 2


def test_no_masks(coco_setup) -> None:
    ws, images, coco, _ = coco_setup
    ingest_coco(ws, coco, images, "coco", no_masks=True)
    assert all(a["mask_rle"] is None for a in rows(ws, "annotations"))


def test_lvis_images_found_under_their_url_folder(tmp_path: Path) -> None:
    """LVIS lists images by COCO URL; images_dir may hold train2017/ and val2017/."""
    ws = Workspace.init(tmp_path / "ws")
    write_images(tmp_path / "coco_root" / "train2017")
    report = ingest_coco(ws, write_json(tmp_path / "lvis.json", lvis_dict()), tmp_path / "coco_root", "lvis")
    assert report.rows_skipped == 0 and report.images_added == 3
    assert all("/train2017/" in r["file_path"] for r in rows(ws, "images"))


def test_crash_mid_commit_is_rolled_back(coco_setup, monkeypatch) -> None:
    ws, images, coco, _ = coco_setup
    real = Workspace.write_part

    def crash(self, table, part, data):
        if table == "ingest_batches":
            raise KeyboardInterrupt("killed before the commit marker")
        return real(self, table, part, data)

    monkeypatch.setattr(Workspace, "write_part", crash)
    with pytest.raises(KeyboardInterrupt):
        ingest_coco(ws, coco, images, "coco")
    monkeypatch.setattr(Workspace, "write_part", real)
    assert data_parts(ws)  # the parts were renamed in, the marker is missing

    report = ingest_coco(ws, coco, images, "coco")
    assert report.committed and report.annotations_added == 5 and report.images_added == 3
    assert len(rows(ws, "annotations")) == 5 and len(rows(ws, "images")) == 3
    assert all(report.batch in p.name for p in data_parts(ws))


def test_annotations_sorted_by_shard_in_parts(tmp_path: Path) -> None:
    ws = Workspace.init(tmp_path / "ws", overrides=["workspace.shard_size=1"])
    images = write_images(tmp_path / "images")
    ingest_coco(ws, write_json(tmp_path / "coco.json", coco_dict()), images, "coco")
    import pyarrow.parquet as pq

    (part,) = [p for p in ws.parts("annotations")]
    assert part.name.startswith("ingest-") and part.name.endswith("-0.parquet")
    shards = pq.read_table(part).column("shard").to_pylist()
    assert shards == sorted(shards) and set(shards) == {0, 1, 2}
    assert ws.read_shard("annotations", 1).num_rows == 2


def test_large_batches_are_split_into_parts_by_shard(tmp_path: Path) -> None:
    overrides = ["workspace.shard_size=1", "ingest.annotations_per_part=2"]
    ws = Workspace.init(tmp_path / "ws", overrides=overrides)
    images = write_images(tmp_path / "images")
    ingest_coco(ws, write_json(tmp_path / "coco.json", coco_dict()), images, "coco")
    ingest_coco(ws, write_json(tmp_path / "lvis.json", lvis_dict()), images, "lvis")
    import pyarrow.parquet as pq

    parts = ws.parts("annotations")
    assert len(parts) == 6  # per batch, 2 + 2 + 1 annotations on shards 0, 1, 2: one part per shard
    for p in parts:
        shards = pq.read_table(p).column("shard").to_pylist()
        assert shards == sorted(shards)
    anns = {a["annotation_id"]: a for a in ws.read("annotations").to_pylist()}
    assert len(anns) == 10 and anns["lvis:205"]["link_to"] == "coco:105"
    assert anns["lvis:201"]["link_to"] == "coco:101"


def test_exif_focal_length(tmp_path: Path) -> None:
    from PIL import Image

    images = tmp_path / "images"
    images.mkdir()
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 28  # FocalLengthIn35mmFilm
    Image.new("RGB", (40, 30)).save(images / "a.jpg", exif=exif)
    Image.new("RGB", (40, 30), (9, 9, 9)).save(images / "b.jpg")
    d = {
        "images": [
            {"id": 1, "file_name": "a.jpg", "width": 40, "height": 30},
            {"id": 2, "file_name": "b.jpg", "width": 40, "height": 30},
        ],
        "annotations": [],
        "categories": [{"id": 1, "name": "thing"}],
    }
    ws = Workspace.init(tmp_path / "ws")
    ingest_coco(ws, write_json(tmp_path / "a.json", d), images, "coco")
    focal = {r["image_id"]: r["exif_focal_px"] for r in rows(ws, "images")}
    # 35 mm equivalent is defined on the 43.27 mm film diagonal; this image's diagonal is 50 px
    assert focal["coco:1"] == pytest.approx(28 * 50 / 43.2666, rel=1e-4)
    assert focal["coco:2"] is None
