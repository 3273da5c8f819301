"""End to end in Debian's headless Chromium against a real uvicorn on loopback: enter a state,
see the recommendation drawn (with the API key the service asks for, once per tab), change one
cutter and see the what-if reward change, submit feedback and find the row in the database."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import httpx
import pytest
from web_support import DEFAULT_N, serve

pytestmark = pytest.mark.browser

API_KEY = "e2e-key"
LIFE = [round(1.0 - 0.015 * i, 3) for i in range(DEFAULT_N)]
LIFE[9] = 0.0  # a broken cutter, to be drawn crossed out
LIFE[30] = 0.04


@pytest.fixture(scope="module")
def live(chromium, web_models: Path, tmp_path_factory: pytest.TempPathFactory):
    database = tmp_path_factory.mktemp("live") / "live.sqlite"
    with serve(web_models, f"sqlite:///{database}", api_key=API_KEY) as base:
        yield base, database


def _open(page, base: str, key: str | None = API_KEY) -> None:
    """Open the advisor; with ``key``, as a tab that was given the key before (the prompt
    itself is tested in test_the_key_is_asked_once_and_kept_for_the_tab)."""
    if key is not None:
        page.add_init_script(f"sessionStorage.setItem('tbm-api-key', {json.dumps(key)})")
    page.goto(f"{base}/")
    page.wait_for_selector("body[data-ready='true']")


def _rows(database: Path, sql: str, *args) -> list[tuple]:
    with sqlite3.connect(database) as db:
        return db.execute(sql, args).fetchall()


def _whatif_settled(page) -> str:
    page.wait_for_function(
        "() => { const t = document.querySelector('#reward-whatif').textContent;"
        " return t !== '' && t !== '...'; }"
    )
    return page.inner_text("#reward-whatif")


def test_recommend_modify_and_submit_feedback(page, live):
    base, database = live
    _open(page, base, key=None)
    page.fill("#cutter-life", ", ".join(str(v) for v in LIFE))
    page.fill("#tbm-id", "TBM-E2E")
    page.fill("#stroke", "42")
    page.click("#recommend-btn")
    # The service wants a key: a wrong one is refused and asked for again, then the right one.
    page.wait_for_selector("#key-dialog[open]")
    page.fill("#key-dialog-input", "wrong")
    page.click("#key-dialog-ok")
    page.wait_for_selector("#key-dialog[open]")  # asked again after the 401
    page.fill("#key-dialog-input", API_KEY)
    page.click("#key-dialog-ok")
    page.wait_for_selector("#result:not([hidden])")

    # The recommendation drawn: every cutter, the broken one crossed out, the plan on top.
    assert page.locator("#cutterhead g.cutter").count() == DEFAULT_N
    assert page.locator('g.cutter[data-index="9"] .broken-cross').count() == 1
    assert page.locator('g.cutter[data-index="10"] text.cutter-life').text_content() == "85"
    assert page.locator('g.cutter[data-index="40"] .replace-ring').count() == 1
    arrows = page.locator("path.move-arrow")
    drawn = {
        (int(arrows.nth(k).get_attribute("data-from")), int(arrows.nth(k).get_attribute("data-to")))
        for k in range(arrows.count())
    }
    assert drawn == {(30, 12), (22, 5)}

    rec_id, reward, nothing, rule, q = _rows(
        database,
        "SELECT id, estimated_reward, do_nothing_reward, json_extract(baseline, "
        "'$.estimated_reward'), q_value FROM recommendations WHERE tbm_id = 'TBM-E2E'",
    )[0]
    assert page.inner_text("#reward-model") == f"{reward:.3f}"
    assert page.inner_text("#reward-nothing") == f"{nothing:.3f}"
    assert page.inner_text("#reward-rule") == f"{rule:.3f}"
    assert page.inner_text("#q-value") == f"{q:.3f}"
    # The manifest's held-out comparison next to the stroke's rewards (web_support.EVALUATION).
    held_out = page.inner_text("#heldout")
    assert "3 episodes of 1000 strokes: this model 901.25, rule-threshold 870.50" in held_out
    assert "model minus rule +30.75 [20.50, 41.00]" in held_out
    assert "scores more than this model" not in held_out
    assert _whatif_settled(page) == f"{reward:.3f}"
    assert page.is_disabled("#modified-btn")

    # Leave cutter 40 instead of replacing it: the what-if is scored again, no reload.
    page.evaluate("window.__sameDocument = true")
    page.click('g.cutter[data-index="40"]')
    assert "Cutter 40" in page.inner_text("#cutter-panel-title")
    page.click('#cutter-panel-body button[data-action="leave"]')
    page.wait_for_function(
        "(before) => { const t = document.querySelector('#reward-whatif').textContent;"
        " return t !== '...' && t !== before; }",
        arg=f"{reward:.3f}",
    )
    whatif = page.inner_text("#reward-whatif")
    expected = httpx.post(
        f"{base}/evaluate",
        json={"cutter_life": LIFE, "replace": [], "move": [{"from": 22, "to": 5},
                                                          {"from": 30, "to": 12}]},
    ).json()["estimated_reward"]
    assert whatif == f"{expected:.3f}"
    assert page.evaluate("window.__sameDocument") is True
    assert page.locator('g.cutter[data-index="40"] .replace-ring').count() == 0
    assert "Replace cutter 40" not in page.inner_text("#plan-list")
    assert page.is_disabled("#accept-btn")

    # Submit it with the key the tab already holds: not asked again.
    page.fill("#operator", "Ana")
    page.fill("#feedback-comment", "left 40 for the next stop")
    page.click("#modified-btn")
    page.wait_for_selector("#feedback-status:not([hidden])")
    assert page.locator("#key-dialog[open]").count() == 0
    assert "Feedback recorded" in page.inner_text("#feedback-status")
    assert "your plan submitted" in page.inner_text("#feedback-status")
    assert page.evaluate("sessionStorage.getItem('tbm-api-key')") == API_KEY
    assert page.evaluate("localStorage.length") == 0

    rows = _rows(
        database,
        "SELECT decision, performed, operator, comment FROM feedback WHERE recommendation_id = ?",
        rec_id,
    )
    assert len(rows) == 1
    decision, performed, operator, comment = rows[0]
    assert decision == "modified"
    assert json.loads(performed) == {"replace": [], "move": [{"from": 22, "to": 5},
                                                             {"from": 30, "to": 12}]}
    assert (operator, comment) == ("Ana", "left 40 for the next stop")


def test_held_out_line_says_when_the_rule_scores_more_or_nothing_is_known(page, live):
    base, _ = live
    _open(page, base)
    page.fill("#cutter-life", ", ".join(str(v) for v in LIFE))
    for model, expected, amber in (
        ("lagging", "model minus rule -10.25 [-14.50, -6.00]. On those episodes the "
         "rule-based policy scores more than this model.", True),
        ("idle", "This model has no held-out evaluation in its manifest", False),
    ):
        page.select_option("#model", model)
        page.click("#recommend-btn")
        page.wait_for_function(
            "(id) => document.querySelector('#rec-meta').textContent.startsWith(id + ' ')",
            arg=model,
        )
        assert expected in page.inner_text("#heldout")
        classes = page.get_attribute("#heldout", "class").split()
        assert ("warn" in classes) is amber


def test_latest_state_of_a_tbm_and_errors_in_words(page, live):
    base, database = live
    # What the machine itself sent, as in the field: straight to the API.
    sent = httpx.post(
        f"{base}/recommend",
        json={"cutter_life": LIFE, "tbm_id": "TBM-FIELD", "stroke": 7, "blocky_broken": [9]},
        headers={"X-API-Key": API_KEY},
    ).json()
    _open(page, base, key=None)
    # The key typed into the form this time; a machine's latest state needs it too.
    page.fill("#api-key", API_KEY)

    page.fill("#tbm-id", "NO-SUCH")
    page.click("#load-latest-btn")
    page.wait_for_selector("#error:not([hidden])")
    message = page.inner_text("#error")
    assert "Not found: TBM 'NO-SUCH' has sent no state yet" in message
    assert "{" not in message and "detail" not in message

    page.fill("#tbm-id", "TBM-FIELD")
    page.click("#load-latest-btn")
    page.wait_for_selector("#result:not([hidden])")
    assert page.is_hidden("#error")
    assert sent["recommendation_id"][:8] in page.inner_text("#notice")
    assert page.input_value("#stroke") == "7"
    assert page.locator('g.cutter[data-index="9"] .blocky-ring').count() == 1
    assert page.locator("path.move-arrow").count() == 2
    assert _whatif_settled(page) == f"{sent['estimated_reward']:.3f}"

    # A refusal by the service (stroke out of range) reads as a sentence naming the field.
    page.fill("#stroke", "9000000000")
    page.click("#recommend-btn")
    page.wait_for_selector("#error:not([hidden])")
    message = page.inner_text("#error")
    assert message.startswith("The service refused the request - stroke:")
    assert "{" not in message

    # Reject the machine's recommendation, with the key from the form.
    page.fill("#feedback-comment", "head blocked")
    page.click("#reject-btn")
    page.wait_for_selector("#feedback-status:not([hidden])")
    assert "rejected" in page.inner_text("#feedback-status")
    assert _rows(
        database,
        "SELECT decision, comment FROM feedback WHERE recommendation_id = ?",
        sent["recommendation_id"],
    ) == [("rejected", "head blocked")]

    # The operator changes their mind: the page sends it as a correction (one decision per
    # recommendation, issue 15), and both stay in the history.
    page.fill("#feedback-comment", "head free after all")
    page.click("#accept-btn")
    page.wait_for_function(
        "document.querySelector('#feedback-status').textContent.includes('correcting')"
    )
    assert "accepted" in page.inner_text("#feedback-status")
    assert page.is_hidden("#error")
    first, second = _rows(
        database,
        "SELECT id, decision, corrects FROM feedback WHERE recommendation_id = ? ORDER BY id",
        sent["recommendation_id"],
    )
    assert first[1:] == ("rejected", None) and second[1:] == ("accepted", first[0])


def test_tablet_touch_changes_the_plan_and_the_page_fits(chromium, live):
    base, _ = live
    context = chromium.new_context(
        viewport={"width": 768, "height": 1024}, has_touch=True, is_mobile=True,
        device_scale_factor=1,
    )
    try:
        page = context.new_page()
        page.set_default_timeout(15_000)
        _open(page, base)
        page.tap("#fill-new-btn")
        page.tap("#recommend-btn")
        page.wait_for_selector("#result:not([hidden])")
        before = _whatif_settled(page)
        page.tap('g.cutter[data-index="3"]')
        page.tap('#cutter-panel-body button[data-action="replace"]')
        page.wait_for_function(
            "(b) => { const t = document.querySelector('#reward-whatif').textContent;"
            " return t !== '...' && t !== b; }",
            arg=before,
        )
        assert page.locator('g.cutter[data-index="3"] .replace-ring').count() == 1
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        box = page.locator("#cutterhead").bounding_box()
        assert box is not None and box["width"] <= 768
        # Buttons big enough for a finger.
        assert page.locator("#accept-btn").bounding_box()["height"] >= 44
    finally:
        context.close()


def test_the_key_is_asked_once_and_kept_for_the_tab(chromium, live):
    base, database = live
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    try:
        page = context.new_page()
        page.set_default_timeout(15_000)
        _open(page, base, key=None)
        page.fill("#cutter-life", ", ".join(str(v) for v in LIFE))
        page.fill("#tbm-id", "TBM-KEY")
        # Cancelled: nothing is sent, and the page says why.
        page.click("#recommend-btn")
        page.wait_for_selector("#key-dialog[open]")
        page.click("#key-dialog button[value='cancel']")
        page.wait_for_selector("#error:not([hidden])")
        assert "needs an API key" in page.inner_text("#error")
        count = "SELECT COUNT(*) FROM recommendations WHERE tbm_id = 'TBM-KEY'"
        assert _rows(database, count) == [(0,)]
        # Given once, then kept: the next recommendation, and one after a reload, ask nothing.
        page.click("#recommend-btn")
        page.wait_for_selector("#key-dialog[open]")
        page.fill("#key-dialog-input", API_KEY)
        page.click("#key-dialog-ok")
        page.wait_for_selector("#result:not([hidden])")
        assert _rows(database, count) == [(1,)]
        for stored, reload in ((2, False), (3, True)):
            if reload:
                page.reload()
                page.wait_for_selector("body[data-ready='true']")
                page.fill("#cutter-life", ", ".join(str(v) for v in LIFE))
                page.fill("#tbm-id", "TBM-KEY")
            page.click("#recommend-btn")
            deadline = time.monotonic() + 15
            while _rows(database, count) != [(stored,)] and time.monotonic() < deadline:
                time.sleep(0.1)
            assert _rows(database, count) == [(stored,)]
            assert page.locator("#key-dialog[open]").count() == 0
        assert page.evaluate("sessionStorage.getItem('tbm-api-key')") == API_KEY
        assert page.evaluate("localStorage.length") == 0
        assert context.cookies() == []
        # Another tab has its own session storage: asked again.
        other = context.new_page()
        other.set_default_timeout(15_000)
        _open(other, base, key=None)
        other.fill("#cutter-life", ", ".join(str(v) for v in LIFE))
        other.click("#recommend-btn")
        other.wait_for_selector("#key-dialog[open]")
    finally:
        context.close()
