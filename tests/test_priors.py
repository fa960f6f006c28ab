"""Size priors: LLM estimation against the fake OpenAI server, import/export, builtin file, config."""

from __future__ import annotations

import json
import re
import threading
from pathlib import Path

import pytest

from datagen.config import SECTIONS, render_toml
from datagen.priors import (
    BUILTIN_PRIORS_PATH,
    CACHE_FILE,
    OMNI3D_CATEGORIES,
    OMNI3D_EVAL_CATEGORIES,
    OMNI3D_IGNORE_LABELS,
    PriorsFileError,
    builtin_prior_rows,
    effective_priors,
    estimate_priors,
    export_priors,
    import_priors,
    read_priors,
)
from datagen.store import Workspace
from datagen.synth.shapes import CATEGORIES
from datagen.synth.street import STREET_CATEGORIES
from schemas import AnnotationRow, rows_to_table
from stages.priors import PriorsStage

try:  # `python -m pytest` puts the repo root on sys.path; plain `pytest` puts tests/ there
    from tests.fake_openai_server import Behaviour, FakeOpenAIServer, chat_completion, malformed, status
except ModuleNotFoundError:
    from fake_openai_server import Behaviour, FakeOpenAIServer, chat_completion, malformed, status  # type: ignore

GOOD = {"shortest_min": 0.4, "shortest_max": 0.6, "middle_min": 0.45, "middle_max": 0.7, "longest_min": 0.8,
        "longest_max": 1.2, "is_flat": False, "is_elongated": False, "max_depth_width_ratio": 2.5,
        "size_class": "fixed"}
MIN_GT_MAX = {**GOOD, "shortest_min": 0.9}  # schema-invalid: shortest_min > shortest_max
CATEGORY_RE = re.compile(r'Object category: "([^"]+)"')


@pytest.fixture(autouse=True)
def _no_proxy_no_key(monkeypatch: pytest.MonkeyPatch) -> None:
    # A proxy from the environment would swallow loopback requests; a real key must never be sent.
    for var in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy"):
        monkeypatch.delenv(var, raising=False)
    for var in ("OPENAI_API_KEY", "DATAGEN_LLM_BASE_URL", "DATAGEN_LLM_MODEL", "DATAGEN_LLM_API_KEY_ENV"):
        monkeypatch.delenv(var, raising=False)


def category_of(request_json: dict) -> str:
    m = CATEGORY_RE.search(request_json["messages"][1]["content"])
    assert m, request_json["messages"]
    return m.group(1)


class ScriptedLLM:
    """Per-category behaviour: a list consumed one per request, the last entry repeating."""

    def __init__(self, script: dict[str, list[Behaviour]]):
        self.script = script
        self.seen: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, request_json: dict) -> Behaviour:
        cat = category_of(request_json)
        with self._lock:
            i = self.seen.get(cat, 0)
            self.seen[cat] = i + 1
        plan = self.script.get(cat, [good()])
        return plan[min(i, len(plan) - 1)]


def good(**changes: object) -> Behaviour:
    return Behaviour(200, chat_completion(json.dumps({**GOOD, **changes})))


def make_ws(root: Path, categories: list[str], source: str = "coco") -> Workspace:
    ws = Workspace.init(root)
    anns = [AnnotationRow(annotation_id=f"{source}:{i}", image_id="img:0", shard=0, source=source,
                          source_annotation_id=str(i), category_id=c, bbox_xyxy=[0, 0, 10, 10], area=100.0,
                          ingest_batch="b0") for i, c in enumerate(categories)]
    ws.write_part("annotations", "ingest-b0.parquet", rows_to_table(AnnotationRow, anns))
    return ws


def llm_sets(base_url: str) -> list[str]:
    """Fast failure paths: tiny backoffs, two retries, one re-ask."""
    return [f"llm.base_url={json.dumps(base_url)}", "llm.backoff_base_s=0.001", "llm.backoff_max_s=0.01",
            "llm.max_retries=2", "llm.max_reasks=1", "llm.timeout_s=5.0", "llm.requests_per_minute=0"]


def errors_of(ws: Workspace) -> dict[str, dict]:
    return {r["key"]: r for r in ws.query("SELECT * FROM errors WHERE stage = 'priors'").to_pylist()}


def test_estimate_retries_and_records_errors(tmp_path):
    script = ScriptedLLM({
        "chair": [good()],
        "cup": [status(500), good(shortest_min=0.05, shortest_max=0.1, middle_min=0.06, middle_max=0.12,
                                  longest_min=0.08, longest_max=0.15)],
        "lamp": [Behaviour(429, {"error": {"message": "slow down"}}, 0.0, {"Retry-After": "0"}), good()],
        "sofa": [malformed()],
        "table": [Behaviour(200, chat_completion(json.dumps(MIN_GT_MAX)))],
        "bed": [status(500)],
    })
    ws = make_ws(tmp_path / "ws", ["chair", "cup", "lamp", "sofa", "table", "bed", "chair"])
    with FakeOpenAIServer(script) as srv:
        config = ws.config(llm_sets(srv.base_url))
        rep = estimate_priors(ws, config, progress=False)
        first_requests = srv.request_count

        assert rep.categories == 6 and sorted(rep.requested) == ["bed", "chair", "cup", "lamp", "sofa", "table"]
        assert rep.estimated == 3 and rep.retries >= 4  # cup 1, lamp 1, bed 2
        assert set(rep.failed) == {"sofa", "table", "bed"}
        assert rep.failed["sofa"].startswith("invalid_output") and rep.failed["table"].startswith("invalid_output")
        assert rep.failed["bed"].startswith("http_status")
        assert any("3 failed" in line for line in rep.lines)

        errors = errors_of(ws)
        assert set(errors) == {"sofa", "table", "bed"}
        assert errors["table"]["kind"] == "invalid_output" and "shortest_min" in errors["table"]["message"]
        assert "not valid JSON" in errors["sofa"]["message"]
        assert errors["bed"]["kind"] == "http_status" and "500" in errors["bed"]["message"]

        rows = {r["category_id"]: r for r in read_priors(ws, "llm").to_pylist()}
        assert set(rows) == {"chair", "cup", "lamp"}
        cup = rows["cup"]
        assert (cup["model"], cup["prompt_version"], cup["origin"]) == ("gpt-4.1-mini", "v1", "llm")
        assert json.loads(cup["raw_reply"])["longest_max"] == 0.15 and cup["longest_max"] == 0.15

        body = srv.requests[0]
        assert body["model"] == "gpt-4.1-mini" and body["temperature"] == 0.0
        assert body["response_format"]["json_schema"]["strict"] is True
        assert "generous" in body["messages"][0]["content"] and "JSON object only" in body["messages"][0]["content"]

        # The failures recover: a rerun asks only about them, and their error rows go away.
        script.script = {}
        rep2 = estimate_priors(ws, config, progress=False)
        assert sorted(rep2.requested) == ["bed", "sofa", "table"] and rep2.estimated == 3 and rep2.ok
        assert srv.request_count == first_requests + 3
        assert errors_of(ws) == {}
        assert len(read_priors(ws, "llm")) == 6


def test_cache_makes_second_run_send_nothing(tmp_path):
    ws = make_ws(tmp_path / "ws", ["chair", "cup", "lamp"])
    with FakeOpenAIServer(ScriptedLLM({})) as srv:
        config = ws.config(llm_sets(srv.base_url))
        rep = estimate_priors(ws, config, progress=False)
        assert rep.sent == 3 and rep.from_cache == 0 and srv.request_count == 3
        assert (ws.root / CACHE_FILE).exists()
        # Nothing lacks a prior: nothing to ask.
        rep = estimate_priors(ws, config, progress=False)
        assert rep.requested == [] and srv.request_count == 3
        # Asking again (force, or after losing the table) is answered from the cache.
        rep = estimate_priors(ws, config, progress=False, force=True)
        assert rep.sent == 0 and rep.from_cache == 3 and rep.estimated == 3 and srv.request_count == 3
        ws.remove_parts("size_priors", "llm.parquet")
        rep = estimate_priors(ws, config, progress=False)
        assert rep.sent == 0 and rep.from_cache == 3 and srv.request_count == 3
        # A new prompt is a new question: cache misses, requests go out.
        rep = estimate_priors(ws, ws.config([*llm_sets(srv.base_url), "priors.prompt_version=v2",
                                             'priors.system_prompt="Be terse. JSON only."']), progress=False)
        assert rep.sent == 3 and srv.request_count == 6
        assert {r["prompt_version"] for r in read_priors(ws, "llm").to_pylist()} == {"v2"}


def test_offline_lists_misses(tmp_path):
    ws = make_ws(tmp_path / "ws", ["chair", "cup", "lamp"])
    with FakeOpenAIServer(ScriptedLLM({})) as srv:
        config = ws.config(llm_sets(srv.base_url))
        estimate_priors(ws, config, progress=False, categories=["chair"])
        assert srv.request_count == 1
        ws.remove_parts("size_priors", "llm.parquet")
        rep = estimate_priors(ws, config, offline=True, progress=False)
        assert srv.request_count == 1  # offline: nothing sent
    assert sorted(rep.misses) == ["cup", "lamp"] and rep.estimated == 1 and rep.from_cache == 1
    assert {k: e["kind"] for k, e in errors_of(ws).items()} == {"cup": "cache_miss", "lamp": "cache_miss"}
    assert any("not in the cache: " in line for line in rep.lines)


def test_prompt_names_category_and_synonyms(tmp_path):
    from datagen.priors import Category, prior_request

    ws = make_ws(tmp_path / "ws", ["couch"])
    cfg = ws.config()["priors"]
    req = prior_request(Category("couch", "couch", ["sofa", "couch"]), cfg)  # type: ignore[arg-type]
    user = req.messages[1]["content"]
    assert 'Object category: "couch" (also called: sofa).' in user and "{name}" not in user
    assert req.params == {"temperature": 0.0} and req.request_id == "couch"


CSV_HEADER = ("category_id,shortest_min,shortest_max,middle_min,middle_max,longest_min,longest_max,is_flat,"
              "is_elongated,max_depth_width_ratio,size_class\n")


def test_import_export_roundtrip(tmp_path):
    ws = make_ws(tmp_path / "ws", ["chair", "rug"])
    f = tmp_path / "mine.csv"
    f.write_text(CSV_HEADER + "Chair,0.4,0.6,0.45,0.7,0.8,1.2,false,false,2.5,fixed\n"
                 "rug,0.005,0.03,0.6,3,0.9,4,true,false,6,variable\n")
    assert import_priors(ws, f) == 2
    rows = {r["category_id"]: r for r in read_priors(ws, "user").to_pylist()}
    assert set(rows) == {"chair", "rug"}  # ids normalized like the vocabulary
    assert rows["rug"]["is_flat"] is True and rows["rug"]["size_class"] == "variable"
    assert json.loads(rows["chair"]["raw_reply"])["category_id"] == "Chair"

    out_json, out_csv = tmp_path / "out.json", tmp_path / "out.csv"
    cfg = ws.config(["priors.builtin=false"])
    assert export_priors(ws, out_json, cfg) == 2 and export_priors(ws, out_csv, cfg) == 2
    for path in (out_json, out_csv):
        ws2 = make_ws(tmp_path / f"ws-{path.suffix[1:]}", ["chair"])
        assert import_priors(ws2, path) == 2
        a = read_priors(ws, "user").drop_columns(["raw_reply", "updated_at"]).to_pylist()
        b = read_priors(ws2, "user").drop_columns(["raw_reply", "updated_at"]).to_pylist()
        assert a == b

    # A second import merges: its categories replace, the others stay.
    g = tmp_path / "more.json"
    g.write_text(json.dumps({"rug": {**GOOD, "longest_max": 5.0}, "lamp": GOOD}))
    assert import_priors(ws, g) == 2
    rows = {r["category_id"]: r for r in read_priors(ws, "user").to_pylist()}
    assert set(rows) == {"chair", "rug", "lamp"} and rows["rug"]["longest_max"] == 5.0


@pytest.mark.parametrize("bad, expect", [
    ({"shortest_min": 0.9}, "shortest_min 0.9 > shortest_max"),
    ({"middle_max": 0.5}, "axes not ordered"),
    ({"shortest_min": -0.1}, "greater than 0"),
    ({"size_class": "huge"}, "size_class"),
    ({"shortest_mn": 0.1}, "unknown fields ['shortest_mn']"),
    ({"max_depth_width_ratio": None}, "missing ['max_depth_width_ratio']"),
])
def test_import_rejects_invalid(tmp_path, bad, expect):
    ws = make_ws(tmp_path / "ws", ["chair"])
    f = tmp_path / "bad.json"
    f.write_text(json.dumps([{"category_id": "lamp", **GOOD}, {"category_id": "chair", **GOOD, **bad}]))
    with pytest.raises(PriorsFileError) as e:
        import_priors(ws, f)
    assert expect in str(e.value) and "record 2 (chair)" in str(e.value)
    assert read_priors(ws).num_rows == 0  # all or nothing


def test_user_prior_overrides_and_is_not_reestimated(tmp_path):
    ws = make_ws(tmp_path / "ws", ["chair", "cup"])
    with FakeOpenAIServer(ScriptedLLM({})) as srv:
        config = ws.config([*llm_sets(srv.base_url), "priors.builtin=false"])
        estimate_priors(ws, config, progress=False)
        f = tmp_path / "u.json"
        f.write_text(json.dumps([{"category": "chair", **GOOD, "longest_max": 3.0}]))
        import_priors(ws, f)
        eff = {r["category_id"]: r for r in effective_priors(ws, config).to_pylist()}
        assert eff["chair"]["origin"] == "user" and eff["chair"]["longest_max"] == 3.0
        assert eff["cup"]["origin"] == "llm"
        rep = estimate_priors(ws, config, progress=False, force=True)
        assert rep.requested == ["cup"]


def test_builtin_priors_cover_the_synthetic_demo():
    rows = {r.category_id: r for r in builtin_prior_rows()}
    for spec in (*CATEGORIES, *STREET_CATEGORIES):
        p = rows[spec.name]
        lo = sorted([spec.size_u[0], spec.size_v[0], spec.size_z[0]])
        hi = sorted([spec.size_u[1], spec.size_v[1], spec.size_z[1]])
        t = 1.5 if p.size_class == "fixed" else 3.0
        for axis, a, b in zip(("shortest", "middle", "longest"), lo, hi, strict=True):
            if axis == "shortest" and (p.is_flat or p.is_elongated):
                continue
            # The demo's objects are realistic, so their extremes pass the absolute filter.
            assert getattr(p, f"{axis}_min") / t <= a and b <= getattr(p, f"{axis}_max") * t, (spec.name, axis)
    assert rows["couch"].longest_max == rows["sofa"].longest_max  # synonyms share the entry


# The COCO 80 (Omni3D's lists are in datagen/priors/omni3d.py, with their sources).
COCO80 = ("person|bicycle|car|motorcycle|airplane|bus|train|truck|boat|traffic light|fire hydrant|stop sign|"
          "parking meter|bench|bird|cat|dog|horse|sheep|cow|elephant|bear|zebra|giraffe|backpack|umbrella|handbag|"
          "tie|suitcase|frisbee|skis|snowboard|sports ball|kite|baseball bat|baseball glove|skateboard|surfboard|"
          "tennis racket|bottle|wine glass|cup|fork|knife|spoon|bowl|banana|apple|sandwich|orange|broccoli|carrot|"
          "hot dog|pizza|donut|cake|chair|couch|potted plant|bed|dining table|toilet|tv|laptop|mouse|remote|keyboard|"
          "cell phone|microwave|oven|toaster|sink|refrigerator|book|clock|vase|scissors|teddy bear|hair drier|"
          "toothbrush")


def _names(spec: str) -> list[str]:
    return spec.split("|")


def test_builtin_priors_cover_omni3d_and_coco_with_their_basis():
    rows = {r.category_id: r for r in builtin_prior_rows()}
    omni, coco = OMNI3D_EVAL_CATEGORIES, _names(COCO80)
    assert len(set(omni)) == 50 and len(set(coco)) == 80
    missing = [n for n in (*omni, "dresser mirror", "ottoman", *coco) if n not in rows]
    assert not missing, missing
    # Every entry beyond the synthetic demo's states where its numbers come from.
    records = json.loads(BUILTIN_PRIORS_PATH.read_text())["priors"]
    demo = {s.name for s in (*CATEGORIES, *STREET_CATEGORIES)} | {"tv", "laptop", "book", "person", "potted plant"}
    for rec in records:
        if rec["category"] not in demo:
            assert re.match(r"\[(omni3d|sunrgbd|coco)(, coco)?\] \S", rec.get("note", "")), rec["category"]
    # The furniture of real bedrooms: a bed with its headboard, a dresser with a mirror on top.
    assert rows["night stand"].longest_max <= 1.0 and rows["nightstand"].longest_max == rows["night stand"].longest_max
    assert rows["dresser"].middle_max >= 2.0 and rows["dresser"].shortest_max <= 0.7


# One typical real object per Omni3D category beyond the 50 evaluated ones (sorted axes, m; the
# examples of each entry's note), and a tram for the synonym it resolves through (train).
OMNI3D_TYPICAL = {
    "board": (0.02, 0.9, 1.2), "kitchen pan": (0.05, 0.28, 0.48), "plates": (0.025, 0.27, 0.27),
    "faucet": (0.06, 0.22, 0.4), "tissues": (0.09, 0.12, 0.24), "printer": (0.15, 0.3, 0.42),
    "podium": (0.5, 0.65, 1.2), "cart": (0.55, 0.95, 1.0), "projector": (0.1, 0.23, 0.3),
    "electronics": (0.04, 0.15, 0.22), "computer": (0.2, 0.42, 0.45), "air conditioner": (0.22, 0.3, 0.9),
    "drawers": (0.4, 0.5, 0.6), "coffee maker": (0.22, 0.25, 0.35), "bag": (0.12, 0.3, 0.4),
    "tray": (0.03, 0.3, 0.45), "blanket": (0.05, 2.2, 2.3), "rack": (0.4, 0.4, 1.8), "phone": (0.08, 0.18, 0.22),
    "fire extinguisher": (0.16, 0.25, 0.55), "toys": (0.05, 0.06, 0.12), "ladder": (0.5, 0.8, 1.3),
    "fan": (0.35, 0.45, 1.3), "glass": (0.08, 0.08, 0.12), "toilet paper": (0.1, 0.12, 0.12),
    "closet": (0.6, 1.2, 2.0), "fume hood": (0.85, 1.5, 2.4), "utensils": (0.01, 0.08, 0.32),
    "soundsystem": (0.15, 0.2, 0.25), "fire place": (0.4, 1.2, 1.5), "fireplace": (0.4, 1.2, 1.5),
    "shower curtain": (0.05, 1.8, 1.8), "tram": (2.6, 3.4, 30.0),
}


def test_every_omni3d_category_resolves_to_a_plausible_builtin_prior(tmp_path):
    """All 98 Omni3D names, ingested from an Omni3D-format file, get a builtin prior through the
    lookup `sizes` and `prior_fit` use (effective_priors by category_id); only the ignore label has none."""
    from datagen.ingest import ingest_omni3d
    from tests.ingest_fixtures import omni3d_dict, write_images, write_json

    assert len(OMNI3D_CATEGORIES) == len(set(OMNI3D_CATEGORIES)) == 98
    assert set(OMNI3D_EVAL_CATEGORIES) < set(OMNI3D_CATEGORIES) and set(OMNI3D_IGNORE_LABELS) < set(OMNI3D_CATEGORIES)
    images = [(1, "scene/a.png", 64, 48)]
    data = omni3d_dict(images)
    data["categories"] = [{"id": i, "name": n} for i, n in enumerate(OMNI3D_CATEGORIES)]
    ws = Workspace.init(tmp_path / "ws")
    ingest_omni3d(ws, write_json(tmp_path / "omni3d.json", data), write_images(tmp_path / "images", images))
    ids = {r["source_name"]: r["category_id"] for r in ws.read("category_sources").to_pylist()}
    assert sorted(ids) == sorted(OMNI3D_CATEGORIES)
    eff = {r["category_id"]: r for r in effective_priors(ws, ws.config()).to_pylist()}
    missing = [n for n in OMNI3D_CATEGORIES if ids[n] not in eff and n not in OMNI3D_IGNORE_LABELS]
    assert not missing, missing
    assert all(ids[n] not in eff for n in OMNI3D_IGNORE_LABELS)
    for name in set(OMNI3D_CATEGORIES) - set(OMNI3D_IGNORE_LABELS):
        p = eff[ids[name]]
        assert p["origin"] == "builtin", name
        lo = [p[f"{a}_min"] for a in ("shortest", "middle", "longest")]
        hi = [p[f"{a}_max"] for a in ("shortest", "middle", "longest")]
        assert all(a < b for a, b in zip(lo, hi, strict=True)), (name, lo, hi)
        assert lo == sorted(lo) and hi == sorted(hi), (name, lo, hi)
        # Indoor things and road users: from a few millimetres (a sheet's thickness) to a train.
        assert 0.002 <= lo[0] and hi[2] <= 400.0 and 1.0 < p["max_depth_width_ratio"] <= 50.0, name
    for name, dims in OMNI3D_TYPICAL.items():
        p = eff[ids[name]]
        for a, x in zip(("shortest", "middle", "longest"), dims, strict=True):
            assert p[f"{a}_min"] <= x <= p[f"{a}_max"], (name, a, x)
    # Each name or synonym belongs to one entry, so none resolves to another entry's sizes by accident.
    records = json.loads(BUILTIN_PRIORS_PATH.read_text())["priors"]
    keys = [k for rec in records for k in (rec["category"], *rec["synonyms"])]
    assert len(keys) == len(set(keys))


def test_builtin_priors_cover_the_indoor_preset():
    """The indoor preset's pieces (real sizes) pass the absolute size check of their label's prior."""
    from datagen.synth.furniture import INDOOR_CATEGORIES

    rows = {r.category_id: r for r in builtin_prior_rows()}
    for spec in INDOOR_CATEGORIES:
        p = rows[spec.category]
        lo = sorted([spec.size_u[0], spec.size_v[0], spec.size_z[0]])
        hi = sorted([spec.size_u[1], spec.size_v[1], spec.size_z[1]])
        t = 1.5 if p.size_class == "fixed" else 3.0
        for axis, a, b in zip(("shortest", "middle", "longest"), lo, hi, strict=True):
            if axis == "shortest" and (p.is_flat or p.is_elongated):
                continue
            assert getattr(p, f"{axis}_min") / t <= a and b <= getattr(p, f"{axis}_max") * t, (spec.name, axis)


def test_priors_stage_offline_by_default_and_llm_backend(tmp_path):
    ws = make_ws(tmp_path / "ws", ["chair", "unicorn"])
    with FakeOpenAIServer(ScriptedLLM({"unicorn": [status(400)]})) as srv:
        out = PriorsStage().run(ws, ws.config(llm_sets(srv.base_url)))
        assert srv.request_count == 0  # backend builtin never calls the model
        assert out.summary["by_origin"]["builtin"] == 1 and out.summary["no_prior_categories"] == ["unicorn"]
        assert read_priors(ws, "builtin").num_rows == len(builtin_prior_rows())
        out = PriorsStage().run(ws, ws.config([*llm_sets(srv.base_url), "priors.backend=llm"]))
        assert srv.request_count == 2 and out.errors == 1
        assert out.summary["by_origin"] == {"user": 0, "llm": 1, "builtin": 0}  # llm chair beats builtin chair
        assert errors_of(ws)["unicorn"]["kind"] == "http_status"
        out = PriorsStage().run(ws, ws.config([*llm_sets(srv.base_url), "priors.builtin=false"]))
        assert read_priors(ws, "builtin").num_rows == 0


def test_config_sections(monkeypatch):
    llm, vlm = SECTIONS["llm"](), SECTIONS["vlm"]()
    assert (llm.model, llm.temperature) == ("gpt-4.1-mini", 0.0) and vlm.model == "Qwen3.5-9B"
    for name in ("priors", "sizes", "llm", "vlm"):
        missing = [k for k, f in SECTIONS[name].model_fields.items() if not f.description]
        assert not missing, (name, missing)
    s = SECTIONS["sizes"]()
    assert (s.fixed_tolerance, s.variable_tolerance, s.fine_grained_fixed_tolerance,
            s.fine_grained_variable_tolerance, s.fine_grained_sources) == (1.5, 3.0, 2.5, 5.0, ["v3det"])


def test_env_overrides_and_toml(tmp_path, monkeypatch):
    monkeypatch.setenv("DATAGEN_VLM_MODEL", "my-vlm")
    ws = Workspace.init(tmp_path / "ws")
    config = ws.config()
    assert config["vlm"].model == "my-vlm" and config["llm"].model == "gpt-4.1-mini"  # type: ignore[attr-defined]
    text = render_toml(config)
    assert "[priors]" in text and "[sizes]" in text and "min_axis_proportion = 0.05" in text


def test_vocabulary_from_categories_view(tmp_path):
    from datagen.priors import vocabulary
    from schemas import CategorySourceRow

    ws = make_ws(tmp_path / "ws", ["couch", "zebra"])
    cats = [CategorySourceRow(category_id="couch", name="couch", source="coco", source_category_id="63",
                              source_name="couch", ingest_batch="b0"),
            CategorySourceRow(category_id="couch", name="couch", source="lvis", source_category_id="982",
                              source_name="sofa", synonyms=["sofa", "couch"], ingest_batch="b1"),
            CategorySourceRow(category_id="lamp", name="lamp", source="lvis", source_category_id="7",
                              source_name="lamp", ingest_batch="b1")]
    ws.write_part("category_sources", "ingest-b0.parquet", rows_to_table(CategorySourceRow, cats))
    vocab = {c.category_id: c for c in vocabulary(ws)}
    assert set(vocab) == {"couch", "lamp", "zebra"}  # the vocabulary, plus annotated categories missing there
    assert "sofa" in vocab["couch"].synonyms and vocab["zebra"].synonyms == []
