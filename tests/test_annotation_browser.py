"""The annotation web app in a real browser: the pinned Playwright driving the system Chromium.

Playwright's own browser download is unreachable here, so the tests launch ``/usr/bin/chromium``
(`make setup` installs it); without it, or without the annotation extra, they skip and say why.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
PLAYWRIGHT_PIN = "1.66.0"

pytest.importorskip("fastapi", reason="the annotation extra (fastapi, uvicorn, playwright) is not installed")
sync_api = pytest.importorskip("playwright.sync_api", reason="the annotation extra's playwright is not installed")
if not CHROMIUM.exists():
    pytest.skip(f"{CHROMIUM} is missing (make setup installs the chromium package)", allow_module_level=True)

from tests.annotation_fixtures import Server, bad_answer, build_study, good_answer  # noqa: E402

CODE = "C0MPLETE42"


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        yield b
        b.close()


def test_the_pinned_playwright_drives_the_system_chromium(browser):
    assert importlib.metadata.version("playwright") == PLAYWRIGHT_PIN
    assert browser.version.split(".")[0].isdigit()
    page = browser.new_page()
    page.set_content("<p id=x>hi</p><script>document.getElementById('x').textContent = 'from js'</script>")
    assert page.text_content("#x") == "from js"
    page.close()


def _keys(answer: dict, letters: list[str]) -> list[str]:
    """The keys a keyboard user presses: the candidate (1-5, 0 = none), then the rating (g a u 2)."""
    first = "0" if answer["choice"] is None else str(letters.index(answer["choice"]) + 1)
    keys = {"good_fit": "g", "acceptable": "a", "unacceptable_3d": "u", "unacceptable_2d": "2"}
    return [first, keys[answer["quality"]]]


def _do_batch_by_keyboard(page, truth, answer, shots: Path | None = None) -> int:
    """Answer every task of the open batch page with the keyboard only; the number answered. The test reads
    each task's id and letters from the task API (through the page's own cookies) to know what to press."""
    api = page.get_attribute("body", "data-api")
    base = page.url.split("/a/")[0]
    total = int(page.get_attribute("body", "data-total"))
    n = 0
    for i in range(int(page.get_attribute("body", "data-start")), total):
        sync_api.expect(page.locator("#progress")).to_have_text(f"Task {i + 1} of {total}")
        t = page.context.request.get(f"{base}{api}/tasks/{i}").json()
        page.wait_for_selector(f"#candidates .letter-{t['letters'][-1]}")
        for k in _keys(answer(truth[t["task_id"]]), t["letters"]):
            page.keyboard.press(k)
        assert page.is_enabled("#submit")
        # at 1280x800 the whole task fits: no sideways scrolling, the submit button on screen
        assert page.evaluate("document.documentElement.scrollWidth") <= 1280
        box = page.locator("#submit").bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, box
        if shots is not None and n == 0:
            page.wait_for_load_state("networkidle")
            page.screenshot(path=str(shots / f"task-{t['task_id'].replace(':', '_')}.png"), full_page=True)
        n += 1
        if i + 1 == total:
            with page.expect_navigation(url="**/done"):
                page.keyboard.press("Enter")
        else:
            page.keyboard.press("Enter")
    return n


def test_screening_fail_then_pass_then_a_main_batch_by_keyboard(browser, tmp_path):
    fx = build_study(tmp_path, main_batches=2, main_tasks=6, main_gold=2)
    shots = tmp_path / "screenshots"
    shots.mkdir()
    env = {"DATAGEN__ANNOTATION__COMPLETION_CODE": CODE,
           "DATAGEN__ANNOTATION__REDIRECT_URL": f"https://app.prolific.com/submissions/complete?cc={CODE}"}
    with Server(fx, env=env) as server:
        # one id answers carelessly and fails screening
        ctx = browser.new_context(viewport={"width": 1280, "height": 800})
        page = ctx.new_page()
        page.goto(f"{server.url}/start?PROLIFIC_PID=browser-fail&STUDY_ID=s&SESSION_ID=x")
        assert "/a/" in page.url
        assert _do_batch_by_keyboard(page, fx.truth, bad_answer) == 10
        assert page.is_visible("#not-qualified")
        page.goto(f"{server.url}/start?PROLIFIC_PID=browser-fail")
        assert "no further batches" in page.text_content("#message")
        ctx.close()

        # another passes, continues to a main batch and completes it
        ctx = browser.new_context(viewport={"width": 1280, "height": 800})
        page = ctx.new_page()
        page.goto(f"{server.url}/start?PROLIFIC_PID=browser-pass&STUDY_ID=s&SESSION_ID=y")
        assert _do_batch_by_keyboard(page, fx.truth, good_answer, shots=shots) == 10
        assert "You qualified" in page.content()
        page.click("#continue")
        page.wait_for_url("**/a/*")
        assert "Batch" in page.text_content(".title")
        assert _do_batch_by_keyboard(page, fx.truth, good_answer, shots=shots) == 6
        assert page.text_content("#completion-code") == CODE
        assert CODE in page.get_attribute("#redirect", "href")
        page.screenshot(path=str(shots / "done.png"))
        ctx.close()
    saved = sorted(p.name for p in shots.iterdir())
    assert len(saved) == 3 and all((shots / n).stat().st_size > 10_000 for n in saved[:-1]), saved
