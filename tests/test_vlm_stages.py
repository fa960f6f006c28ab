"""The VLM stages (depicted, composite, vlm_score, vlm_select, small_upgrade) against a loopback fake VLM.

The fake VLM answers from the image it is sent, like a real one: the test paints markers into copies
of the session workspace's images (a magenta square at one object's box centre = a poster; a cyan
corner = a composite image; one image replaced by a side-by-side collage, which the seam pre-check
answers without a call) and the server reads them back from the crop. For scores it measures the
drawn wireframe (letter A's red) against the drawn 2D box (yellow) in the crop: their bounding-box
IoU sets the totals, so each candidate's crop decides its row. The paper thresholds are checked on
crafted candidate_scores rows, each flipped by its config key.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

try:
    from tests.fake_openai_server import FakeOpenAIServer, chat_completion
except ImportError:  # pragma: no cover - run from tests/
    from fake_openai_server import FakeOpenAIServer, chat_completion  # type: ignore

VLM_STAGES = ["composite", "depicted", "vlm_score", "small_upgrade", "vlm_select"]
MAGENTA = np.array([255, 0, 255])
CYAN = np.array([0, 255, 255])
RED = np.array([230, 25, 75])  # render.style LETTER_RGB["A"]: the candidate's wireframe
YELLOW = np.array([255, 225, 25])  # render.style TARGET_RGB: the 2D box


# -- the fake VLM ---------------------------------------------------------------------------------
def _image_of(req: dict) -> np.ndarray:
    parts = req["messages"][-1]["content"]
    url = next(p["image_url"]["url"] for p in parts if p["type"] == "image_url")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB")).astype(int)


def _text_of(req: dict) -> str:
    return " ".join(p["text"] for p in req["messages"][-1]["content"] if p["type"] == "text")


def _bbox(mask: np.ndarray) -> np.ndarray | None:
    ys, xs = np.nonzero(mask)
    return None if len(xs) == 0 else np.array([xs.min(), ys.min(), xs.max(), ys.max()], dtype=float)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def scores_from_crop(img: np.ndarray) -> dict:
    """What the fake scorer answers for a crop: totals from the wireframe/2D-box overlap it sees."""
    red = _bbox(np.abs(img - RED).max(axis=-1) <= 8)
    yellow = _bbox(np.abs(img - YELLOW).max(axis=-1) <= 8)
    iou = _iou(red, yellow) if red is not None and yellow is not None else 0.0
    if iou >= 0.9:
        return {"category": 1, "scale": 2, "translation": 2, "shape": 2, "rotation": 2, "tilt": 2}  # 11
    if iou >= 0.7:
        return {"category": 1, "scale": 2, "translation": 2, "shape": 2, "rotation": 2, "tilt": 1}  # 10
    if iou >= 0.4:
        return {"category": 1, "scale": 1, "translation": 1, "shape": 2, "rotation": 2, "tilt": 1}  # 8
    return {"category": 0, "scale": 0, "translation": 1, "shape": 1, "rotation": 1, "tilt": 1}  # 4


def fake_vlm(req: dict):
    img = _image_of(req)
    text = _text_of(req)
    if "depiction" in text:
        h, w = img.shape[:2]
        centre = img[h // 2 - 1: h // 2 + 2, w // 2 - 1: w // 2 + 2].reshape(-1, 3)
        poster = bool(np.all(np.abs(centre - MAGENTA).max(axis=-1) <= 40))
        out = {"depicted": poster, "kind": "poster" if poster else "none", "confidence": 0.9 if poster else 0.95}
    elif "sub-images" in text:
        out = {"composite": bool(np.abs(img[2, 2] - CYAN).max() <= 40), "confidence": 0.8}
    elif "wireframe" in text:
        out = scores_from_crop(img)
    else:
        return 400, {"error": {"message": f"unknown prompt {text[:80]!r}"}}, 0.0
    return 200, chat_completion(json.dumps(out), model="fake-vlm"), 0.0


# -- the workspace -------------------------------------------------------------------------------
def _copy_workspace(src, dst: Path):
    """A copy of the session workspace whose images are copies too (the test paints them)."""
    from datagen.store import Workspace

    shutil.copytree(src.root, dst / "ws")
    ws = Workspace.open(dst / "ws")
    (dst / "images").mkdir()
    for part in ws.parts("images"):
        t = pq.read_table(part)
        paths = []
        for image_id, path in zip(t["image_id"].to_pylist(), t["file_path"].to_pylist(), strict=True):
            new = dst / "images" / (image_id.replace(":", "_") + Path(path).suffix)
            shutil.copy(path, new)
            paths.append(str(new))
        t = t.set_column(t.schema.get_field_index("file_path"), "file_path", pa.array(paths, pa.string()))
        ws.write_part("images", part.name, t)
    return ws


def _paint(path: str, fn) -> None:
    img = np.asarray(Image.open(path).convert("RGB")).copy()
    img = fn(img)
    Image.fromarray(img.astype(np.uint8)).save(path)


@pytest.fixture(scope="module")
def marked(vlm_workspace, tmp_path_factory):
    """The copied workspace, its markers, and the ids they mark."""
    ws = _copy_workspace(vlm_workspace, tmp_path_factory.mktemp("vlm"))
    imgs = ws.query("SELECT i.image_id, i.file_path, count(*) AS n FROM images i JOIN objects o USING (image_id) "
                    "GROUP BY ALL ORDER BY image_id").to_pylist()
    assert len(imgs) >= 4
    poster_img, composite_img, collage_img, other_img = imgs[0], imgs[1], imgs[2], imgs[3]
    # The depicted marker: the largest object of the first image.
    poster = ws.query("SELECT annotation_id, bbox_xyxy FROM objects WHERE image_id = ? ORDER BY "
                      "(bbox_xyxy[3] - bbox_xyxy[1]) * (bbox_xyxy[4] - bbox_xyxy[2]) DESC LIMIT 1",
                      [poster_img["image_id"]]).to_pylist()[0]
    x0, y0, x1, y1 = poster["bbox_xyxy"]
    cx, cy = round((x0 + x1) / 2), round((y0 + y1) / 2)

    def square(img):
        img[cy - 6: cy + 7, cx - 6: cx + 7] = MAGENTA
        return img

    def corner(img):
        img[:24, :24] = CYAN
        return img

    other = np.asarray(Image.open(other_img["file_path"]).convert("RGB"))

    def collage(img):  # two photos side by side with a white gutter, a common collage layout
        h, w = img.shape[:2]
        right = np.asarray(Image.fromarray(other).resize((w - w // 2, h)))
        img[:, w // 2:] = right
        img[:, w // 2 - 3: w // 2 + 3] = 255
        return img

    _paint(poster_img["file_path"], square)
    _paint(composite_img["file_path"], corner)
    _paint(collage_img["file_path"], collage)
    return {"ws": ws, "poster": poster["annotation_id"], "composite": composite_img["image_id"],
            "collage": collage_img["image_id"], "n_images": len(imgs)}


def _overrides(url: str) -> list[str]:
    return [f"vlm.base_url='{url}'", "vlm.model='fake-vlm'"]


def _rows(ws, sql: str, params=None) -> list[dict]:
    return ws.query(sql, params).to_pylist()


# -- the stages against the fake VLM -------------------------------------------------------------
def test_vlm_stages_write_their_rows_from_the_crops(marked, tmp_path, monkeypatch):
    from datagen.engine.runner import run_stages
    from datagen.export.omni3d import export_split
    from datagen.vlm.crops import image_rgb, original_K, wireframe_crop
    from datagen.vlm.scoring import scored_candidates_sql

    ws = marked["ws"]
    monkeypatch.delenv("DATAGEN_OFFLINE", raising=False)
    with FakeOpenAIServer(fake_vlm) as srv:
        rep = run_stages(ws, VLM_STAGES, _overrides(srv.base_url), force=VLM_STAGES)
        assert rep.ok, [f for s in rep.stages for f in s.failures]
        first = list(srv.requests)

    # Every request: temperature 0, a strict JSON schema, an image part.
    assert first
    for req in first:
        assert req["temperature"] == 0
        assert req["response_format"]["type"] == "json_schema"
        assert req["response_format"]["json_schema"]["strict"] is True
        assert any(p["type"] == "image_url" and p["image_url"]["url"].startswith("data:image/png;base64,")
                   for p in req["messages"][-1]["content"])
        assert req["model"] == "fake-vlm"

    # depicted: one annotation-level row per object; the marked one fails as a poster.
    dep = {r["annotation_id"]: r for r in _rows(ws, "SELECT * FROM filter_results WHERE filter = 'depicted'")}
    n_objects = _rows(ws, "SELECT count(*) AS n FROM objects")[0]["n"]
    assert len(dep) == n_objects
    assert all(r["candidate_id"] is None for r in dep.values())
    assert not dep[marked["poster"]]["passed"] and dep[marked["poster"]]["reason"] == "poster"
    assert dep[marked["poster"]]["value"] == pytest.approx(0.9)
    assert sum(not r["passed"] for r in dep.values()) == 1
    assert {r["reason"] for a, r in dep.items() if a != marked["poster"]} == {"none"}

    # composite: the cyan-cornered image by the VLM, the collage by the seam pre-check (no call).
    comp = _rows(ws, "SELECT image_id, passed, reason FROM filter_results WHERE filter = 'composite'")
    assert len(comp) == n_objects
    failed = {r["image_id"]: r["reason"] for r in comp if not r["passed"]}
    assert set(failed) == {marked["composite"], marked["collage"]}
    assert failed[marked["composite"]] == "vlm" and failed[marked["collage"]].startswith("seam_precheck: vertical")
    n_composite_calls = sum("sub-images" in _text_of(r) for r in first)
    assert n_composite_calls == marked["n_images"] - 1
    replies = _rows(ws, "SELECT * FROM vlm_replies WHERE stage = 'composite'")
    assert len(replies) == marked["n_images"]
    by_key = {r["key"]: r for r in replies}
    assert by_key[marked["collage"]]["model"] == "seam_precheck"
    assert by_key[marked["composite"]]["model"] == "fake-vlm" and by_key[marked["composite"]]["prompt_version"] == "v1"

    # vlm_score: each candidate's row is what its own crop says (re-rendered here), with model and prompt.
    scores = {r["candidate_id"]: r for r in _rows(ws, "SELECT * FROM candidate_scores")}
    todo = ws.query(scored_candidates_sql(ws.config(_overrides("http://127.0.0.1:9/v1")))).to_pylist()
    assert len(scores) == len(todo) > 10
    bad_images = {marked["composite"], marked["collage"]}
    assert not any(r["image_id"] in bad_images or r["annotation_id"] == marked["poster"] for r in todo)
    rgb = {}
    for r in todo:
        rgb.setdefault(r["image_id"], image_rgb(r))
        crop = wireframe_crop(rgb[r["image_id"]], original_K(r), r["bbox_xyxy"], r["center_cam"], r["dimensions"],
                              r["R_cam"], 0.3, 448)
        want = scores_from_crop(crop.astype(int))
        got = scores[r["candidate_id"]]
        assert {k: got[k] for k in want} == want, r["candidate_id"]
        assert got["total"] == sum(want.values()) and got["scorer"] == "vlm"
        assert got["model"] == "fake-vlm" and got["prompt_version"] == "v1" and json.loads(got["reply"]) == want
    totals = [s["total"] for s in scores.values()]
    assert 11 in totals and min(totals) <= 10  # both outcomes of the threshold occur

    # vlm_select: one row per annotation with a scored candidate that passed every filter (the
    # small objects' candidates are scored for small_upgrade); a candidate when the best total is 11.
    fails: dict[str, set] = {}
    for r in _rows(ws, "SELECT candidate_id, filter FROM filter_results WHERE candidate_id IS NOT NULL AND NOT passed"):
        fails.setdefault(r["candidate_id"], set()).add(r["filter"])
    best = {}
    for s in scores.values():
        if s["candidate_id"] not in fails:
            best[s["annotation_id"]] = max(best.get(s["annotation_id"], 0), s["total"])
    sel = {r["annotation_id"]: r for r in _rows(ws, "SELECT * FROM selections_vlm")}
    assert set(sel) == set(best)
    for a, r in sel.items():
        assert r["method"] == "vlm"
        if best[a] > 10:
            assert r["candidate_id"] is not None and scores[r["candidate_id"]]["total"] == 11 and r["reasons"] == []
        else:
            assert r["candidate_id"] is None and r["reasons"] == ["vlm_below_threshold"]

    # small_upgrade: the small objects whose best qualifying candidate (only failure small_object;
    # total >= 10, category 1, generator in the set, IoU >= 0.5 at 10) gets a row.
    cand = {r["candidate_id"]: r for r in _rows(ws, "SELECT candidate_id, generator, iou2d FROM final_candidates")}
    gens = {"labelany3d", "sam3d", "ransac_pca"}
    small = {s["annotation_id"] for s in scores.values() if fails.get(s["candidate_id"]) == {"small_object"}}
    want_up = {s["annotation_id"] for s in scores.values()
               if fails.get(s["candidate_id"]) == {"small_object"} and s["category"] == 1 and s["total"] >= 10
               and cand[s["candidate_id"]]["generator"] in gens
               and (s["total"] == 11 or (cand[s["candidate_id"]]["iou2d"] or -1) >= 0.5)}
    up = {r["annotation_id"]: r for r in _rows(ws, "SELECT * FROM selections_small_upgrade")}
    assert small and want_up and set(up) == want_up  # the workspace has small objects, some upgraded
    for r in up.values():
        assert r["method"] == "vlm" and r["reasons"] == ["small_upgrade"] and r["candidate_id"] in scores
        assert fails[r["candidate_id"]] == {"small_object"} and scores[r["candidate_id"]]["total"] >= 10

    # annotation_status reflects them.
    st = {r["annotation_id"]: r for r in _rows(ws, "SELECT * FROM annotation_status")}
    assert st[marked["poster"]]["ignore3D"] == 1 and "depicted" in st[marked["poster"]]["reasons"]
    comp_anns = {r["annotation_id"] for r in _rows(ws, "SELECT annotation_id FROM objects WHERE image_id IN (?, ?)",
                                                     [marked["composite"], marked["collage"]])}
    assert comp_anns and all(st[a]["ignore3D"] == 1 and "composite" in st[a]["reasons"] for a in comp_anns)
    for a, r in sel.items():
        if r["candidate_id"] is None:
            assert st[a]["ignore3D"] == 1 and "vlm_below_threshold" in st[a]["reasons"]
            assert st[a]["selection_method"] == "vlm"
        else:
            assert st[a]["selected_candidate_id"] == r["candidate_id"] and st[a]["score_total"] == 11
    for a, r in up.items():  # the upgrade overrides small_object
        assert st[a]["ignore3D"] == 0 and st[a]["selected_candidate_id"] == r["candidate_id"]
        assert "small_object" not in st[a]["reasons"] and st[a]["score_total"] >= 10
    for a in small - set(up) - set(sel):
        assert st[a]["ignore3D"] == 1 and "small_object" in st[a]["reasons"]
    # Export: the composite images are absent; the poster is ignore3D with its reason.
    export_split(ws, "all", tmp_path / "export", depth=False)
    data = json.loads((tmp_path / "export" / "all.json").read_text())
    exported = {im["datagen_id"] for im in data["images"]}
    assert not exported & bad_images and len(exported) == _rows(ws, "SELECT count(*) AS n FROM images")[0]["n"] - 2
    ann = {a["datagen_id"]: a for a in data["annotations"]}
    assert ann[marked["poster"]]["ignore3D"] == 1 and not ann[marked["poster"]]["valid3D"]
    assert "depicted" in ann[marked["poster"]]["ignore_reasons"]
    for a, r in sel.items():  # the VLM's choice is exported; below the threshold, ignore3D with its reason
        if r["candidate_id"] is None:
            assert ann[a]["ignore3D"] == 1 and "vlm_below_threshold" in ann[a]["ignore_reasons"]
        else:
            assert ann[a]["source_model"] == cand[r["candidate_id"]]["generator"]
    for a, r in up.items():  # an upgraded small object is exported with its box; only Omni3D's own
        # is_ignore rules (e.g. min_height, for the tiniest) may still drop it
        assert ann[a]["source_model"] == cand[r["candidate_id"]]["generator"]
        assert ann[a]["valid3D"] or any(x.startswith("omni3d:") for x in ann[a]["ignore_reasons"])
    assert any(ann[a]["valid3D"] for a in up)

    # A forced rerun sends nothing: every reply comes from the cache.
    before = {t: ws.read(t).sort_by([(c, "ascending") for c in key]) for t, key in
              (("filter_results", ("annotation_id", "filter")), ("candidate_scores", ("candidate_id",)),
               ("selections_vlm", ("annotation_id",)))}
    with FakeOpenAIServer(fake_vlm) as srv:
        rep = run_stages(ws, VLM_STAGES, _overrides(srv.base_url), force=VLM_STAGES)
        assert rep.ok and srv.request_count == 0

    # --offline with an empty cache: the misses are listed, nothing changes.
    (ws.root / "llm_cache.duckdb").rename(ws.root / "llm_cache.saved")
    monkeypatch.setenv("DATAGEN_OFFLINE", "1")
    try:
        with FakeOpenAIServer(fake_vlm) as srv:
            rep = run_stages(ws, VLM_STAGES, _overrides(srv.base_url), force=VLM_STAGES)
            assert srv.request_count == 0
        assert not rep.ok
        msgs = " ".join(f for s in rep.stages for f in s.failures)
        assert "offline:" in msgs and "not in the cache" in msgs and marked["poster"] in msgs
        # The same through the CLI: `datagen run --offline` lists the misses and exits non-zero.
        from typer.testing import CliRunner

        from datagen.cli import app

        with FakeOpenAIServer(fake_vlm) as srv:
            args = ["run", "-w", str(ws.root), "--stage", "depicted", "--force", "--offline"]
            for o in _overrides(srv.base_url):
                args += ["--set", o]
            res = CliRunner().invoke(app, args, catch_exceptions=False)
            assert srv.request_count == 0
        out = res.stdout + res.stderr
        assert res.exit_code != 0 and "not in the cache" in out and marked["poster"] in out, out
        for t, key in (("filter_results", ("annotation_id", "filter")), ("candidate_scores", ("candidate_id",)),
                       ("selections_vlm", ("annotation_id",))):
            assert ws.read(t).sort_by([(c, "ascending") for c in key]).equals(before[t]), t
    finally:
        monkeypatch.delenv("DATAGEN_OFFLINE")
        (ws.root / "llm_cache.duckdb").unlink(missing_ok=True)
        (ws.root / "llm_cache.saved").rename(ws.root / "llm_cache.duckdb")


    # sample: with a budget above the pool, every file is taken but the composite ones (no export holds them).
    monkeypatch.setenv("DATAGEN_OFFLINE", "1")  # nothing to send: sample reads the tables the VLM stages wrote
    rep = run_stages(ws, ["sample"], _overrides("http://127.0.0.1:9/v1") + ["sample.val_images=100",
                                                                             "sample.test_images=0"], force=["sample"])
    assert rep.ok, [f for s in rep.stages for f in s.failures]
    split = {r["image_id"] for r in _rows(ws, "SELECT image_id FROM splits")}
    assert split and not split & bad_images


def test_without_a_vlm_the_stages_are_recorded_as_skipped(vlm_workspace, tmp_path):
    from datagen.engine.runner import run_stages
    from datagen.store import Workspace

    shutil.copytree(vlm_workspace.root, tmp_path / "ws")
    ws = Workspace.open(tmp_path / "ws")
    # Without a VLM, scorer = auto falls back to the geometric scorer (tests/test_scorer.py); without
    # its model file either, every VLM stage is skipped.
    rep = run_stages(ws, VLM_STAGES, ["vlm_score.geometric.model='no-such-model.json'"], force=VLM_STAGES)
    assert rep.ok
    for s in rep.stages:
        assert s.summary["skipped"].startswith("skipped: no VLM configured"), s.stage
    runs = {r["stage"]: r["message"] for r in _rows(ws, "SELECT stage, message FROM stage_runs")}
    assert all(runs[s].startswith("skipped: no VLM configured") for s in VLM_STAGES)
    assert _rows(ws, "SELECT count(*) AS n FROM candidate_scores")[0]["n"] == 0
    assert _rows(ws, "SELECT count(*) AS n FROM filter_results WHERE candidate_id IS NULL")[0]["n"] == 0
