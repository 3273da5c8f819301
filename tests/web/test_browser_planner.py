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
from web_support import DEFAULT_N, fixed_plan_model, manifest_fields, serve

from tbmsim.checkpoint import load_checkpoint, read_planner_evaluation
from trainer.__main__ import main as trainer_main
from trainer.agents import save_checkpoint
from trainer.planner_evaluation import store_planner_evaluation

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ENTRY = [0.85] * DEFAULT_N
ENTRY[9] = 0.0  # a cutter at 0: an entry the planner decides
ENTRY[12] = 0.05
ENTRY[30] = 0.04
NO_ENTRY = [0.6] * DEFAULT_N
# Blocky rock broke a cutter near the centre (2) and one near the gauge (30); 31 is worn out.
WIDE = [0.85] * DEFAULT_N
WIDE[2] = WIDE[30] = 0.0
WIDE[31] = 0.03


@pytest.fixture(scope="module")
def live(chromium, web_models: Path, tmp_path_factory: pytest.TempPathFactory):
    """``fixed`` measured with the planner (2 episodes), ``idle`` not measured, and ``behind``
    (never acts, like idle) measured, then stored as if the planner had lost to the model
    alone."""
    root = tmp_path_factory.mktemp("planned-models")
    for name in ("fixed", "idle"):
        shutil.copytree(web_models / name, root / name)
    # Its own id: a copied folder would carry idle's, and a models folder serves one per id.
    save_checkpoint(fixed_plan_model({}), root / "behind", **manifest_fields("behind"))
    (root / "DEFAULT").write_text("fixed\n", encoding="utf-8")
    for name in ("fixed", "behind"):
        code = trainer_main(["evaluate-planner", str(root / name), "--episodes", "2", "--write"])
        assert code == 0
    measured = read_planner_evaluation(root / "behind")
    lost = measured.planner_minus_model.model_copy(
        update={"mean": -0.2, "ci95_low": -0.3, "ci95_high": -0.1, "per_seed": [-0.2, -0.2]}
    )
    store_planner_evaluation(
        load_checkpoint(root / "behind"), measured.model_copy(update={"planner_minus_model": lost})
    )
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
    chosen_plan = next(c for c in report["candidates"] if c["name"] == report["chosen"])
    assert sorted(chosen_plan["replace"]) == drawn
    assert page.inner_text("#accept-btn") == "Accept planner's plan"
    assert page.inner_text("#advised-label") == "Planner's plan"
    assert "The plan shown is the model's" not in note
    # Where the planner lost to the rule on held-out episodes the service advises the rule's
    # plan, and the page says so (this tiny model's planner did: its file says by how much).
    advises_rule = answer["recommended_source"] == "baseline"
    assert page.is_visible("#advice-note") is advises_rule
    if advises_rule:
        assert "the planner scored below the rule" in page.inner_text("#advice-note")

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

    # An entry across the whole head: the planner narrows its span by moving the worn cutter
    # at 31 onto 2 (tbmsim.narrowing), says so, and the page draws and offers that plan.
    note = _recommend(page, "fixed", WIDE)
    answer = httpx.post(
        f"{base}/recommend", json={"cutter_life": WIDE, "model": "fixed", "planner": "rollout"}
    ).json()
    report = answer["planner"]
    assert report["narrowed"] is True and answer["move"] == report["move"]
    assert {"from": 31, "to": 2} in answer["move"] and 2 not in answer["replace"]
    moved = ", ".join(f"{m['from']} to {m['to']}" for m in answer["move"])
    assert f"inward ({moved}) instead of renewing the inner position" in note
    assert page.inner_text("#accept-btn") == "Accept planner's plan"
    assert "The plan shown is the model's" not in note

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

    # A planner that lost to the model alone leaves the model's advice: the page says whose
    # plan it shows, and the line is amber.
    note = _recommend(page, "behind", ENTRY)
    assert "The plan shown is the model's, not the planner's" in note
    assert "planner minus model -0.20 [-0.30, -0.10]" in note
    assert "warn" in page.get_attribute("#planner-note", "class").split()
    assert page.inner_text("#accept-btn") == "Accept model's plan"
    assert 9 not in _drawn_replacements(page)  # the idle model's own plan, not the planner's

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
