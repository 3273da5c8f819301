"""``"planner": "rollout"`` on POST /recommend (issue 19, item 2; docs/service.md, "The
planner")."""

from __future__ import annotations

import numpy as np
import pytest
from app_support import SMALL_N, full_life

from tbmsim.actions import Plan, apply_plan, moves_to_json
from tbmsim.config import SiteConfig
from tbmsim.narrowing import narrow_span

# Cutters 7 and 30 at 0, some worn: an entry state of the default site.
ENTRY = full_life(c7=0.0, c30=0.0, c31=0.04, c35=0.2, c38=0.08)
HEALTHY = full_life(c7=0.3, c30=0.02, c35=0.5)
VOLATILE = {"recommendation_id", "created_at", "planner"}


def _served(answer) -> set[int]:
    """The cutters an answer's plan renews or hands a moved cutter to."""
    return {*answer["replace"], *(m["to"] for m in answer["move"])}


def _post(client, life, **extra):
    response = client.post("/recommend", json={"cutter_life": life, **extra})
    assert response.status_code == 200, response.text
    return response.json()


def test_at_an_entry_state_the_plan_is_the_planners(client):
    plain = _post(client, ENTRY)
    planned = _post(client, ENTRY, planner="rollout")
    report = planned["planner"]
    assert plain["planner"] is None
    assert report["name"] == "rollout" and report["entry"] is True
    assert planned["recommended_source"] == "planner"
    names = [c["name"] for c in report["candidates"]]
    assert names[0] == "rule" and report["chosen"] in names
    chosen = report["candidates"][names.index(report["chosen"])]
    # The chosen candidate's plan with its span narrowed by moves (tbmsim.narrowing): cutter 7
    # near the centre gets the worn cutter from 31 instead of a new one, and the entry's span
    # starts at 30.
    narrowed = narrow_span(
        np.asarray(ENTRY), Plan.build(replace=chosen["replace"]), SiteConfig(),
        report["settings"]["terminal_price"],
    )
    assert report["narrowed"] is True and narrowed.moves
    assert planned["replace"] == report["replace"] == list(narrowed.replace)
    assert planned["move"] == report["move"] == moves_to_json(narrowed.moves)
    assert {7, 30} <= _served(planned) and 7 not in planned["replace"]
    assert min(planned["replace"] + [m["from"] for m in planned["move"]]) >= 30
    plan = Plan.build(planned["replace"], [(m["from"], m["to"]) for m in planned["move"]])
    plan.validate(len(ENTRY))
    # The rule's candidate is the baseline's plan; the model's own plan is kept in the report.
    assert report["candidates"][0]["replace"] == plain["baseline"]["replace"]
    assert report["model_replace"] == plain["replace"]
    assert report["overrules_rule"] == (report["chosen"] != "rule")
    assert planned["baseline"] == plain["baseline"]
    after = apply_plan(np.asarray(ENTRY), plan).state
    assert planned["cutter_life_after"] == pytest.approx(after.tolist())
    settings = report["settings"]
    assert settings["futures"] >= 2 and settings["horizon"] >= 1
    assert settings["rule"] == plain["baseline"]["policy"]


def test_the_planners_answer_is_the_same_for_the_same_state(client):
    first = _post(client, ENTRY, planner="rollout")
    second = _post(client, ENTRY, planner="rollout")
    assert first["replace"] == second["replace"]
    assert first["planner"]["candidates"] == second["planner"]["candidates"]


def test_where_no_cutter_is_at_zero_the_answer_is_the_models(client):
    plain = _post(client, HEALTHY)
    planned = _post(client, HEALTHY, planner="rollout")
    assert {k: v for k, v in planned.items() if k not in VOLATILE} == {
        k: v for k, v in plain.items() if k not in VOLATILE
    }
    assert planned["planner"]["entry"] is False
    assert planned["planner"]["candidates"] == []
    assert planned["planner"]["chosen"] is None


def test_the_planner_serves_a_small_site_and_is_stored_and_replayed(client):
    life = [1.0, 0.0, 0.3, 0.05, 0.9][:SMALL_N]
    body = {"cutter_life": life, "model": "small-idle", "planner": "rollout",
            "tbm_id": "TBM-P", "stroke": 1}
    first = client.post("/recommend", json=body)
    assert first.status_code == 200, first.text
    assert 1 in first.json()["replace"]
    again = client.post("/recommend", json=body)
    assert again.status_code == 200
    assert again.headers.get("Idempotent-Replayed") == "true"
    assert again.json() == first.json()
    # The same stroke without the option is another body: a 409, as for any other change.
    del body["planner"]
    assert client.post("/recommend", json=body).status_code == 409
    # The drive's end on this site too: with one stroke left only the cutter at 0 is renewed,
    # where the drive going on renews a worn one with it.
    assert set(first.json()["replace"]) > {1}
    last = _post(client, life, model="small-idle", planner="rollout", strokes_left=1)
    assert last["replace"] == [1] and last["planner"]["strokes_left"] == 1


@pytest.mark.parametrize("value", ["bogus", "", 1, True, ["rollout"], {"name": "rollout"}])
def test_a_bad_planner_value_is_a_422_naming_the_field(client, value):
    response = client.post("/recommend", json={"cutter_life": ENTRY, "planner": value})
    assert response.status_code == 422
    locs = [error["loc"] for error in response.json()["detail"]]
    assert ["body", "planner"] in locs


def test_null_is_the_model_alone(client):
    assert _post(client, ENTRY, planner=None)["planner"] is None


def test_a_model_whose_rule_the_planner_cannot_continue_gets_a_422(make_client, tmp_path):
    settings = tmp_path / "site_rules.yaml"
    settings.write_text(
        "best: threshold\nrules:\n  threshold:\n    params: {x: 0.0, k: 0, y: 0.5}\n",
        encoding="utf-8",
    )
    client = make_client(rule_settings=settings)
    response = client.post("/recommend", json={"cutter_life": HEALTHY, "planner": "rollout"})
    assert response.status_code == 422
    (error,) = response.json()["detail"]
    assert error["loc"] == ["body", "planner"]
    assert "urgency rule" in error["msg"] and "threshold" in error["msg"]


def test_the_schema_states_the_option(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    request = schemas["RecommendRequest"]["properties"]["planner"]
    assert request["anyOf"] == [{"type": "string", "const": "rollout"}, {"type": "null"}]
    answer = schemas["Recommendation"]["properties"]
    assert answer["planner"]["anyOf"][0] == {"$ref": "#/components/schemas/PlannerReport"}
    assert answer["recommended_source"]["enum"] == ["model", "baseline", "planner"]
    assert "candidates" in schemas["PlannerReport"]["properties"]


def test_with_a_stored_previous_stroke_the_planner_reads_the_ground(client):
    """The default planner starts its futures in the ground the last stroke's wear shows
    (tbmsim.rollout.last_rotations on the stored life after the last plan)."""
    before = np.asarray(full_life(c7=0.01, c30=0.02, c31=0.05, c35=0.21, c38=0.09))
    first = _post(client, before.tolist(), planner="rollout", tbm_id="TBM-G", stroke=1)
    assert first["planner"]["settings"]["ground"]  # true (the schema gives numbers)
    life = np.asarray(first["cutter_life_after"]) - 0.01
    life[[7, 30]] = 0.0
    life = np.clip(life, 0.0, 1.0)
    planned = _post(client, life.tolist(), planner="rollout", tbm_id="TBM-G", stroke=2)
    assert planned["planner"]["entry"] is True
    assert {7, 30} <= _served(planned)
    # Without the stored stroke (no tbm_id) the futures start anew: still a valid entry plan.
    fresh = _post(client, life.tolist(), planner="rollout")
    assert {7, 30} <= _served(fresh)
    # Other futures: the candidates' advantages differ from those of the stored-stroke answer.
    assert len(fresh["planner"]["candidates"]) > 1
    assert [c["advantage"] for c in fresh["planner"]["candidates"]] != [
        c["advantage"] for c in planned["planner"]["candidates"]
    ]
    # After a gap (stroke 5 follows the stored 2) the wear is of several strokes, not one: the
    # ground is not read, and the futures are the fresh ones.
    gap = _post(client, life.tolist(), planner="rollout", tbm_id="TBM-G", stroke=5)
    assert [c["advantage"] for c in gap["planner"]["candidates"]] == [
        c["advantage"] for c in fresh["planner"]["candidates"]
    ]


def test_at_the_end_of_the_drive_the_planner_renews_only_what_the_last_strokes_need(client):
    """``strokes_left`` (docs/service.md, "The planner"): a drive that ends within the horizon
    cuts the futures at its end, and life left at breakthrough is worth nothing."""
    going_on = _post(client, ENTRY, planner="rollout")
    last = _post(client, ENTRY, planner="rollout", strokes_left=1)
    assert going_on["planner"]["strokes_left"] is None
    assert last["planner"]["strokes_left"] == 1
    # One stroke left: renewing a cutter that still has life costs its replacement and buys
    # nothing, so the plan renews the two cutters at 0 and no other.
    assert _served(going_on) > {7, 30}
    assert last["replace"] == [7, 30] and last["move"] == []
    assert last["planner"]["chosen"] == "broken"
    # A drive that ends beyond the horizon plans as one that goes on.
    far = _post(client, ENTRY, planner="rollout", strokes_left=10**6)
    assert far["replace"] == going_on["replace"]
    assert far["planner"]["candidates"] == going_on["planner"]["candidates"]
    # Without the planner the field changes nothing.
    plain = _post(client, ENTRY)
    alone = _post(client, ENTRY, strokes_left=1)
    assert {k: v for k, v in alone.items() if k not in VOLATILE} == {
        k: v for k, v in plain.items() if k not in VOLATILE
    }


@pytest.mark.parametrize("value", [0, -3, 10**9 + 1, 2.5, "ten", True])
def test_a_bad_strokes_left_is_a_422_naming_the_field(client, value):
    response = client.post(
        "/recommend", json={"cutter_life": ENTRY, "planner": "rollout", "strokes_left": value}
    )
    assert response.status_code == 422
    locs = [error["loc"] for error in response.json()["detail"]]
    assert ["body", "strokes_left"] in locs


def test_the_stored_recommendation_keeps_the_planners_report(client):
    """GET /history/latest (the page's "Load latest state") gives the planner's report of the
    answer the machine got, and null for a request without the option."""
    planned = _post(client, ENTRY, planner="rollout", tbm_id="TBM-H", stroke=1, strokes_left=1)
    latest = client.get("/history/latest", params={"tbm_id": "TBM-H"})
    assert latest.status_code == 200, latest.text
    assert latest.json()["planner"] == planned["planner"]
    assert latest.json()["planner"]["strokes_left"] == 1
    _post(client, ENTRY, tbm_id="TBM-H", stroke=2)
    assert client.get("/history/latest", params={"tbm_id": "TBM-H"}).json()["planner"] is None
