"""The columnar exporter writes the same bytes as the per-row exporter it replaced (issue 20).

The reference is the exporter as it stood at main af69c18, kept verbatim in tests/export_reference.py;
both run on the session's workspaces (built as `datagen demo` builds its own: synth --preset eval,
every stage, masks / box-only / sparse depth) and on a copy with human selections and val/test splits,
in every format and with batches small enough that a split spans several chunks and batches."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import datagen.export.omni3d as exporter
import tests.export_reference as reference


def _same_files(a, b) -> None:
    assert len(a.files) == len(b.files) > 0
    for fa, fb in zip(a.files, b.files, strict=True):
        assert Path(fa).name == Path(fb).name
        if fa.endswith(".parquet"):
            ta, tb = pq.read_table(fa), pq.read_table(fb)
            assert ta.schema.equals(tb.schema) and ta.num_rows == tb.num_rows
            assert ta.equals(tb), fa
        else:
            da, db = Path(fa).read_bytes(), Path(fb).read_bytes()
            assert len(da) == len(db) and da == db, f"{fa} and {fb} differ"
    for k in ("images", "annotations", "valid", "ignored", "depth_maps"):
        assert getattr(a, k) == getattr(b, k), k


def _both(ws, split, fmt, out: Path, depth=False):
    a = reference.export_split(ws, split, out / "reference", fmt=fmt, depth=depth)
    b = exporter.export_split(ws, split, out / "columnar", fmt=fmt, depth=depth)
    _same_files(a, b)
    return b


@pytest.mark.parametrize("name", ["masks", "box_only", "sparse"])
@pytest.mark.parametrize("fmt", ["omni3d", "gt", "predictions", "parquet"])
def test_export_is_byte_identical_to_the_reference(workspaces, tmp_path, name, fmt):
    rep = _both(workspaces[name], "all", fmt, tmp_path)
    assert rep.annotations > 0
    if fmt == "omni3d":
        assert 0 < rep.valid < rep.annotations  # both kinds of records are compared


def test_export_is_byte_identical_with_depth_humans_splits_and_small_batches(workspaces, tmp_path, monkeypatch):
    from datagen.store import Workspace
    from schemas import rows_to_table
    from schemas.selection import SelectionHumanRow as SelectionRow

    shutil.copytree(workspaces["masks"].root, tmp_path / "ws")
    ws = Workspace.open(tmp_path / "ws")
    sel = ws.query("SELECT annotation_id, candidate_id FROM selected WHERE candidate_id IS NOT NULL "
                   "ORDER BY annotation_id").to_pylist()
    assert len(sel) >= 4
    # Human choices: a rated box, an unacceptable one (ignored with its reason), and a rejection.
    rows = [SelectionRow(annotation_id=sel[0]["annotation_id"], candidate_id=sel[0]["candidate_id"],
                         method="human", quality="good_fit"),
            SelectionRow(annotation_id=sel[1]["annotation_id"], candidate_id=sel[1]["candidate_id"],
                         method="human", quality="unacceptable_3d"),
            SelectionRow(annotation_id=sel[-1]["annotation_id"], candidate_id=None, method="human",
                         quality="unacceptable_2d")]
    ws.write_part("selections_human", "human-test.parquet", rows_to_table(SelectionRow, rows))
    for mod in (exporter, reference):
        monkeypatch.setattr(mod, "BATCH", 5)
        monkeypatch.setattr(mod, "ANN_CHUNK", 12)
    n_splits = ws.query("SELECT count(*) AS n FROM splits").to_pylist()[0]["n"]
    splits = ["all", "train_human", "train_synthetic"] + (["val", "test"] if n_splits else [])
    reports = {split: _both(ws, split, "omni3d", tmp_path / split, depth=(split == "all")) for split in splits}
    assert reports["all"].depth_maps > 0 and reports["train_human"].annotations > 0
    _both(ws, "all", "parquet", tmp_path / "parquet")
    _both(ws, "all", "predictions", tmp_path / "predictions")
    text = (tmp_path / "all" / "columnar" / "all.json").read_text()
    assert '"human_quality":"good_fit"' in text and '"human:unacceptable_3d"' in text
