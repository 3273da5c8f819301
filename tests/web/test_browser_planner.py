"""End to end in headless Chromium: the operator page's "Plan ahead at entries" option sends
``"planner": "rollout"``, draws the planner's plan at an entry state, says what the planner
chose and how it did with the model on held-out episodes (the model folder's
planner_evaluation.json, written here by ``python -m trainer evaluate-planner --write``), and
accepting it stores feedback on that very answer. Skipped, with the reason, without Chromium."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import httpx
import pytest
from web_support import DEFAULT_N, serve

from tbmsim.checkpoint import read_planner_evaluation
from trainer.__main__ import main as trainer_main

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ENTRY = [0.85] * DEFAULT_N
ENTRY[9] = 0.0  # a cutter at 0: an entry the planner decides
ENTRY[12] = 0.05
ENTRY[30] = 0.04
NO_ENTRY = [0.6] * DEFAULT_N


@pytest.fixture(scope="module")
def live(chromium, web_models: Path, tmp_path_factory: pytest.TempPathFactory):
    """``fixed`` measured with the planner (2 episodes), ``idle`` not measured."""
    root = tmp_path_factory.mktemp("planned-models")
    for name in ("fixed", "idle"):
        shutil.copytree(web_models / name, root / name)
    (root / "DEFAULT").write_text("fixed\n", encoding="utf-8")
    code = trainer_main(["evaluate-planner", str(root / "fixed"), "--episodes", "2", "--write"])
    assert code == 0
    database = tmp_path_factory.mktemp("planned-live") / "live.sqlite"
    with serve(root, f"sqlite:///{database}") as base:
        yield base, database, root


def _signed(paired) -> str:
    def sign(value: float) -> str:
        return f"{value:+.2f}"

    return f"{sign(paired.mean)} [{sign(paired.ci95_low)}, {sign(paired.ci95_high)}]"


def _drawn_replacements(page) -> list[int]:
    return sorted(
        page.eval_on_selector_all(
            "g.cutter",
            "cutters => cutters.filter((c) => c.querySelector('.replace-ring'))"
            ".map((c) => Number(c.dataset.index))",
        )
    )


def _click_recommend(page) -> None:
    """Recommend, and wait for the new answer (its meta line cleared first: two answers of one
    model within a second read the same)."""
    page.evaluate("document.querySelector('#rec-meta').textContent = ''")
    page.click("#recommend-btn")
    page.wait_for_function("() => document.querySelector('#rec-meta').textContent !== ''")


def _recommend(page, model: str, life: list[float]) -> str:
    page.select_option("#model", model)
    page.fill("#cutter-life", ", ".join(str(v) for v in life))
    _click_recommend(page)
    page.wait_for_selector("#planner-note:not([hidden])")
    return page.inner_text("#planner-note")


def test_the_planner_option_plans_an_entry_and_shows_its_held_out_measurement(page, live):
    base, database, root = live
    page.goto(f"{base}/")
    page.wait_for_selector("body[data-ready='true']")
    assert page.is_checked("#use-planner") is False
    page.check("#use-planner")
    note = _recommend(page, "fixed", ENTRY)

    # The answer the service gives that state (a pure function of it: the same plan again).
    stored = sqlite3.connect(database).execute(
        "SELECT id, replace, request FROM recommendations ORDER BY created_at DESC LIMIT 1"
    ).fetchone()
    rec_id, replace, request = stored[0], json.loads(stored[1]), json.loads(stored[2])
    assert request["planner"] == "rollout"
    answer = httpx.post(
        f"{base}/recommend", json={"cutter_life": ENTRY, "model": "fixed", "planner": "rollout"}
    ).json()
    assert answer["replace"] == replace
    report = answer["planner"]
    assert report["entry"] is True

    # The planner's plan is what the page draws and offers to accept.
    drawn = _drawn_replacements(page)
    assert drawn == sorted(replace)
    assert 9 in drawn
    source = answer["recommended_source"]
    if source == "planner":
        assert page.inner_text("#accept-btn") == "Accept planner's plan"
        assert page.inner_text("#advised-label") == "Planner's plan"
    else:
        assert page.inner_text("#accept-btn") == "Accept model's plan"
        assert "see the warnings" in note

    # What it chose, and how it did with this model on held-out episodes (the file).
    chosen = (
        f'chose "{report["chosen"]}" over the rule\'s own plan'
        if report["overrules_rule"]
        else "kept the rule's own plan"
    )
    assert f"Rollout planner: {chosen}, of {len(report['candidates'])} candidate plans" in note
    held = read_planner_evaluation(root / "fixed")
    assert held is not None
    assert f"With this model on {held.episodes} held-out episodes" in note
    assert f"planner minus best rule {_signed(held.planner_minus_rule)}" in note
    assert f"planner minus model {_signed(held.planner_minus_model)}" in note
    lost = held.planner_minus_rule.mean < 0 or held.planner_minus_model.mean < 0
    assert ("warn" in page.get_attribute("#planner-note", "class").split()) is lost

    # Accepting stores feedback on the planned answer, whose plan is the planner's.
    page.click("#accept-btn")
    page.wait_for_selector("#feedback-status:not([hidden])")
    rows = sqlite3.connect(database).execute(
        "SELECT decision, performed FROM feedback WHERE recommendation_id = ?", (rec_id,)
    ).fetchall()
    assert [(decision, json.loads(performed)) for decision, performed in rows] == [
        ("accepted", None)
    ]

    # One stroke left to breakthrough: the planner renews the cutter at 0 and no other.
    page.fill("#strokes-left", "1")
    note = _recommend(page, "fixed", ENTRY)
    assert "1 stroke left to breakthrough" in note
    assert _drawn_replacements(page) == [9]
    request = json.loads(
        sqlite3.connect(database).execute(
            "SELECT request FROM recommendations ORDER BY created_at DESC LIMIT 1"
        ).fetchone()[0]
    )
    assert request["strokes_left"] == 1
    # 0 strokes left is no drive: the field refuses it and nothing is sent.
    stored = sqlite3.connect(database).execute("SELECT count(*) FROM recommendations").fetchone()
    page.fill("#strokes-left", "0")
    assert page.evaluate("document.querySelector('#strokes-left').validity.valid") is False
    page.click("#recommend-btn")
    page.wait_for_timeout(300)
    assert (
        sqlite3.connect(database).execute("SELECT count(*) FROM recommendations").fetchone()
        == stored
    )
    page.fill("#strokes-left", "")

    # No cutter at 0: nothing to plan, and the model's plan stands.
    note = _recommend(page, "fixed", NO_ENTRY)
    assert "no cutter is at 0, so there is no entry to plan" in note
    assert page.inner_text("#accept-btn") == "Accept model's plan"

    # A model the planner was never measured with says so, in amber, naming the command.
    note = _recommend(page, "idle", ENTRY)
    assert "has not been measured with this model on held-out episodes" in note
    assert "python -m trainer evaluate-planner idle --write" in note
    assert "warn" in page.get_attribute("#planner-note", "class").split()

    # Without the option the request carries no planner and the page shows no planner line.
    page.uncheck("#use-planner")
    page.select_option("#model", "fixed")
    _click_recommend(page)
    assert page.is_hidden("#planner-note")
    request = json.loads(
        sqlite3.connect(database).execute(
            "SELECT request FROM recommendations ORDER BY created_at DESC LIMIT 1"
        ).fetchone()[0]
    )
    assert "planner" not in request


def test_a_loaded_state_shows_the_planners_report_the_machine_got(page, live):
    base, _, _ = live
    page.goto(f"{base}/")
    page.wait_for_selector("body[data-ready='true']")
    page.check("#use-planner")
    page.fill("#tbm-id", "TBM-PLAN")
    page.fill("#stroke", "7")
    page.fill("#strokes-left", "40")
    told = _recommend(page, "fixed", ENTRY)
    assert "40 strokes left to breakthrough" in told
    # A fresh tab loads what the machine was told, the planner's line with it.
    page.goto(f"{base}/")
    page.wait_for_selector("body[data-ready='true']")
    assert page.is_hidden("#planner-note")
    page.fill("#tbm-id", "TBM-PLAN")
    page.click("#load-latest-btn")
    page.wait_for_selector("#planner-note:not([hidden])")
    assert page.inner_text("#planner-note") == told
    assert page.input_value("#stroke") == "7"
