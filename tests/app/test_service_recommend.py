"""POST /recommend: the model's plan, scored by tbmsim, with the rule's plan and safety checks."""

from __future__ import annotations

import re

import numpy as np
import pytest
from app_support import DEFAULT_N, SMALL_N, SMALL_SITE, full_life

from app.db.models import Recommendation
from tbmsim.actions import Plan, apply_plan, decode
from tbmsim.checkpoint import Checkpoint
from tbmsim.config import SiteConfig
from tbmsim.policies import best_rule
from tbmsim.reward import bearing_failure, reward


def _worn_state(seed: int, n: int = DEFAULT_N) -> list[float]:
    rng = np.random.default_rng(seed)
    life = rng.uniform(0.05, 1.0, n)
    life[rng.integers(0, n)] = 0.0
    return [float(v) for v in life]


def test_plan_is_the_sb3_policy_decoded_and_scored_by_tbmsim(client, trained_td3):
    life = _worn_state(1)
    response = client.post("/recommend", json={"cutter_life": life, "blocky_broken": [3]})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["model"] == {"id": "tiny-td3", "algorithm": "TD3"}

    sb3_action, _ = trained_td3.predict(np.asarray(life, dtype=np.float32), deterministic=True)
    decoded = decode(sb3_action, DEFAULT_N)
    inward = tuple(m for m in decoded.moves if not m.outward)
    assert body["replace"] == list(decoded.replace)
    assert body["move"] == [{"from": m.source, "to": m.target} for m in inward]

    plan = Plan(decoded.replace, inward)
    outcome = apply_plan(np.asarray(life), plan)
    config = SiteConfig()
    expected = reward(
        outcome.state, outcome.replaced, outcome.moved, bearing_failure(outcome.state, [3]), config
    )
    assert body["estimated_reward"] == pytest.approx(expected)
    assert body["cutter_life_after"] == pytest.approx(outcome.state.tolist())
    assert body["enter_cutterhead"] is (not plan.is_empty)
    untouched = apply_plan(np.asarray(life), Plan()).state
    assert body["do_nothing_reward"] == pytest.approx(
        reward(untouched, [], [], bearing_failure(untouched, [3]), config)
    )
    assert isinstance(body["q_value"], float)
    if any(m.outward for m in decoded.moves):
        assert any("outward" in w for w in body["warnings"])


def _rule_plans(*states: list[float]) -> list[Plan]:
    """What the best rule does, fed these states one stroke after another."""
    rule = best_rule()
    rule.reset()
    return [rule(np.asarray(state)) for state in states]


def test_baseline_is_the_best_rule_and_every_recommendation_is_stored(client):
    life = full_life(c7=0.0, c8=0.3, c9=0.7)
    response = client.post(
        "/recommend", json={"cutter_life": life, "tbm_id": "TBM-1", "stroke": 12}
    )
    body = response.json()
    baseline = body["baseline"]
    (expected_plan,) = _rule_plans(life)
    assert 7 in expected_plan.replace
    assert baseline["policy"] == best_rule().name
    assert baseline["replace"] == list(expected_plan.replace)
    assert baseline["move"] == [{"from": m.source, "to": m.target} for m in expected_plan.moves]
    assert baseline["enter_cutterhead"] is True
    outcome = apply_plan(np.asarray(life), expected_plan)
    expected = reward(outcome.state, outcome.replaced, outcome.moved, False, SiteConfig())
    assert baseline["estimated_reward"] == pytest.approx(expected)

    database = client.app.state.database
    with database.reading() as session:
        row = session.get(Recommendation, body["recommendation_id"])
        assert row is not None
        assert row.tbm_id == "TBM-1" and row.stroke == 12
        assert row.model_id == "tiny-td3" and row.algorithm == "TD3"
        assert row.cutter_life == life
        assert row.replace == body["replace"] and row.move == body["move"]
        assert row.estimated_reward == pytest.approx(body["estimated_reward"])
        assert row.baseline["replace"] == baseline["replace"]
        assert row.baseline["recommended_source"] == body["recommended_source"]
        assert row.warnings == body["warnings"]
        assert row.request == {
            "cutter_life": life,
            "model": None,
            "blocky_broken": [],
            "tbm_id": "TBM-1",
            "stroke": 12,
            "penetration": None,
            "thrust": None,
        }
        # The answer as sent, kept for a retry of (TBM-1, 12).
        assert row.answer == body
        assert row.created_at.tzinfo is not None
    # Encoded once, as FastAPI encodes the response model: the schema's own JSON, byte for byte.
    from app.schemas import Recommendation as RecommendationBody

    assert response.headers["content-type"] == "application/json"
    again = RecommendationBody.model_validate_json(response.content)
    assert again.model_dump_json(by_alias=True).encode() == response.content


def test_named_model_answers_with_its_own_site(client):
    life = [1.0, 1.0, 1.0, 1.0, 0.0]
    body = client.post("/recommend", json={"cutter_life": life, "model": "small-replace"}).json()
    assert body["model"]["id"] == "small-replace"
    assert body["replace"] == [SMALL_N - 1]
    assert body["cutter_life_after"] == [1.0] * SMALL_N
    w = SMALL_SITE.cutter_weights
    expected = 1.0 - 0.1 * w[-1] / w.sum() - 0.1 * 1 / SMALL_N - 0.15
    assert body["estimated_reward"] == pytest.approx(expected)
    assert body["do_nothing_reward"] == pytest.approx(-1.0)  # 4 of 5 good < 0.85 * 5
    assert body["warnings"] == []
    assert body["recommended_source"] == "model"


def test_unsafe_plan_is_flagged_and_the_rule_offered(client):
    # The idle model leaves a cutter that blocky rock just broke at 0 and too few good cutters.
    life = [1.0, 0.0, 1.0, 1.0, 0.0]
    body = client.post(
        "/recommend", json={"cutter_life": life, "model": "small-idle", "blocky_broken": [1]}
    ).json()
    assert body["enter_cutterhead"] is False
    assert body["estimated_reward"] == -1.0
    assert body["good_cutters_after"] == 3
    assert any("fewer than t*n" in w for w in body["warnings"])
    assert any("cutter(s) 1" in w and "blocky" in w for w in body["warnings"])
    assert body["recommended_source"] == "baseline"
    assert body["baseline"]["replace"] == [1, 4]
    assert body["baseline"]["warnings"] == []
    assert body["baseline"]["estimated_reward"] > body["estimated_reward"]


def test_bearing_failure_alone_is_flagged(client):
    # 40 of 41 good is enough; only the cutter blocky rock broke is left at 0.
    life = full_life(c20=0.0)
    body = client.post(
        "/recommend", json={"cutter_life": life, "model": "idle", "blocky_broken": [20]}
    ).json()
    assert body["bearing_failure"] is True
    assert body["estimated_reward"] == 0.0  # the bearing-failure penalty
    assert [w for w in body["warnings"] if "blocky" in w] == [
        "plan leaves cutter(s) 20, broken by blocky rock in the last stroke, at life 0 "
        "(bearing failure)"
    ]
    assert not any("fewer than" in w for w in body["warnings"])
    assert body["recommended_source"] == "baseline"
    assert body["baseline"]["replace"] == [20]
    assert body["baseline"]["bearing_failure"] is False


def test_worse_than_rule_is_said(client):
    # Nothing is worn: the rule waits (reward 1), the replace-always model pays for an entry.
    body = client.post(
        "/recommend", json={"cutter_life": [1.0] * SMALL_N, "model": "small-replace"}
    ).json()
    assert body["replace"] == [SMALL_N - 1]
    assert body["baseline"]["enter_cutterhead"] is False
    assert body["baseline"]["estimated_reward"] == 1.0
    assert body["recommended_source"] == "baseline"
    assert any("rule-based plan" in w and "more than this plan" in w for w in body["warnings"])


def test_held_out_evidence_decides_where_the_plans_differ(client):
    # Cutter 4 is at 0 and cutter 3 nearly worn: the rule renews both, the model only 4, which
    # costs less on this stroke. A model that lost to the rule on held-out episodes does not get
    # the benefit of that one-stroke reward.
    life = [1.0, 1.0, 1.0, 0.01, 0.0]
    plain = client.post("/recommend", json={"cutter_life": life, "model": "small-replace"}).json()
    assert plain["replace"] == [4] and plain["baseline"]["replace"] == [3, 4]
    assert plain["estimated_reward"] > plain["baseline"]["estimated_reward"]
    assert plain["recommended_source"] == "model"  # no held-out evaluation: the stroke decides
    worse = client.post(
        "/recommend", json={"cutter_life": life, "model": "small-replace-worse"}
    ).json()
    assert worse["recommended_source"] == "baseline"
    assert worse["warnings"] == [
        "on 100 held-out episodes this model scored -0.50 [-0.60, -0.40] per episode against "
        "urgency(horizon=50, urgency=4, span_bonus=25); where their plans differ the rule's is "
        "advised"
    ]
    # Where both plans are the same there is nothing to choose and nothing to say.
    life = [1.0, 1.0, 1.0, 1.0, 0.0]
    same = client.post(
        "/recommend", json={"cutter_life": life, "model": "small-replace-worse"}
    ).json()
    assert same["baseline"]["replace"] == same["replace"] == [4]
    assert same["recommended_source"] == "model" and same["warnings"] == []


def test_a_model_that_beat_the_rule_keeps_its_plan_against_one_stroke(client):
    # Nothing is worn: the rule waits and scores more on this stroke, but this model beat the
    # rule over whole held-out episodes; the one-stroke difference is said, not obeyed.
    body = client.post(
        "/recommend", json={"cutter_life": [1.0] * SMALL_N, "model": "small-replace-better"}
    ).json()
    assert body["baseline"]["estimated_reward"] > body["estimated_reward"]
    assert body["recommended_source"] == "model"
    (warning,) = body["warnings"]
    assert "more than this plan's" in warning
    assert "scored +0.30 [+0.10, +0.50] per episode" in warning
    assert warning.endswith("this plan is advised")
    # ... but an unsafe plan is never advised, whatever the held-out record says.
    unsafe = client.post(
        "/recommend",
        json={"cutter_life": [1.0, 0.0, 1.0, 1.0, 1.0], "model": "small-replace-better",
              "blocky_broken": [1]},
    ).json()
    assert unsafe["bearing_failure"] is True
    assert unsafe["recommended_source"] == "baseline"


def test_baseline_rule_sees_the_machines_last_stroke(client):
    # Two strokes of one machine, the idle model doing nothing: the rule must plan the second
    # as if it had seen the first (the wear forecast reads the last stroke's wear).
    rng = np.random.default_rng(7)
    first = [float(v) for v in rng.uniform(0.3, 1.0, DEFAULT_N)]
    wear = np.linspace(0.001, 0.2, DEFAULT_N)
    second = [float(v) for v in np.clip(np.asarray(first) - wear, 0.0, None)]
    second[5] = 0.0
    for state in (first, second):
        body = client.post(
            "/recommend", json={"cutter_life": state, "model": "idle", "tbm_id": "W"}
        ).json()
    expected = _rule_plans(first, second)[1]
    assert body["baseline"]["replace"] == list(expected.replace)
    alone = client.post("/recommend", json={"cutter_life": second, "model": "idle"}).json()
    assert alone["baseline"]["replace"] == list(_rule_plans(second)[0].replace)


def test_history_model_gets_the_previous_state_after_the_plan(client, monkeypatch):
    seen: list[np.ndarray | None] = []
    original = Checkpoint.observe

    def spy(self, cutter_life, previous_life_after=None):
        seen.append(None if previous_life_after is None else np.array(previous_life_after))
        return original(self, cutter_life, previous_life_after)

    monkeypatch.setattr(Checkpoint, "observe", spy)
    first = {"cutter_life": [0.9, 0.8, 0.7, 0.6, 0.5], "model": "small-history", "tbm_id": "A"}
    assert client.post("/recommend", json=first).status_code == 200
    assert seen[-1] is None
    # Another machine's strokes are not this one's history.
    other = {**first, "tbm_id": "B", "cutter_life": [0.1] * SMALL_N}
    assert client.post("/recommend", json=other).status_code == 200
    second = {**first, "cutter_life": [0.85, 0.7, 0.6, 0.5, 0.4]}
    assert client.post("/recommend", json=second).status_code == 200
    # The idle model changed nothing, so the state after the first plan is its input.
    assert seen[-1].tolist() == pytest.approx(first["cutter_life"])


def test_no_active_model_is_503_but_a_named_one_works(make_client):
    client = make_client(active_model="no-such-model")
    assert client.get("/models").json()["active_model"] is None
    response = client.post("/recommend", json={"cutter_life": full_life()})
    assert response.status_code == 503
    assert "no active model" in response.json()["detail"]
    named = client.post("/recommend", json={"cutter_life": full_life(), "model": "tiny-td3"})
    assert named.status_code == 200


def test_unknown_model_is_404(client):
    response = client.post("/recommend", json={"cutter_life": full_life(), "model": "nope"})
    assert response.status_code == 404
    assert "'nope'" in response.json()["detail"]
    assert "tiny-td3" in response.json()["detail"]


def _error_fields(response) -> list[str]:
    assert response.status_code == 422, response.text
    body = response.json()
    assert "message" in body and body["detail"]
    for error in body["detail"]:
        assert set(error) == {"loc", "msg", "type"}  # the input is never echoed
    return [".".join(str(p) for p in e["loc"]) for e in body["detail"]]


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        (b'{"cutter_life": [NaN, 1.0]}', "body.cutter_life.0"),
        (b'{"cutter_life": [1.0, Infinity]}', "body.cutter_life.1"),
        (b'{"cutter_life": [1.0, -Infinity, 1.0]}', "body.cutter_life.1"),
        (b'{"cutter_life": [1.0, 1.0], "stroke": NaN}', "body.stroke"),
        (b'{"cutter_life": [1.0, 1.0], "tbm_id": "x", "blocky_broken": [NaN]}',
         "body.blocky_broken.0"),
    ],
)
def test_non_finite_numbers_are_422_naming_the_field(client, raw, field):
    response = client.post("/recommend", content=raw, headers={"content-type": "application/json"})
    assert field in _error_fields(response)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"cutter_life": [1.0] * 40 + [1.2]}, "body.cutter_life.40"),
        ({"cutter_life": [-0.1] + [1.0] * 40}, "body.cutter_life.0"),
        ({"cutter_life": ["abc"] + [1.0] * 40}, "body.cutter_life.0"),
        ({"cutter_life": [None] + [1.0] * 40}, "body.cutter_life.0"),
        ({"cutter_life": "1,1,1"}, "body.cutter_life"),
        ({"cutter_life": [1.0]}, "body.cutter_life"),
        ({}, "body.cutter_life"),
        ({"cutter_life": full_life(), "blocky_broken": [-1]}, "body.blocky_broken.0"),
        ({"cutter_life": full_life(), "blocky_broken": [2, 2]}, "body.blocky_broken"),
        ({"cutter_life": full_life(), "stroke": -3}, "body.stroke"),
        ({"cutter_life": full_life(), "stroke": 1.5}, "body.stroke"),
        ({"cutter_life": full_life(), "model": "../etc"}, "body.model"),
        ({"cutter_life": full_life(), "blocky_brokn": [1]}, "body.blocky_brokn"),
    ],
)
def test_bad_values_are_422_naming_the_field(client, body, field):
    assert field in _error_fields(client.post("/recommend", json=body))


def test_wrong_length_for_the_model_is_422(client):
    response = client.post("/recommend", json={"cutter_life": [1.0] * SMALL_N})
    assert _error_fields(response) == ["body.cutter_life"]
    assert "expected 41 values" in response.json()["message"]
    response = client.post(
        "/recommend", json={"cutter_life": full_life(), "model": "small-idle"}
    )
    assert "expected 5 values" in response.json()["message"]


def test_blocky_index_beyond_the_model_is_422(client):
    response = client.post(
        "/recommend",
        json={"cutter_life": [1.0] * SMALL_N, "model": "small-idle", "blocky_broken": [5]},
    )
    assert _error_fields(response) == ["body.blocky_broken.0"]


@pytest.mark.parametrize(
    "raw", [b'{"cutter_life": [1, 1', b"not json", b"", b"[1, 2]", b'"text"']
)
def test_malformed_json_is_422(client, raw):
    response = client.post("/recommend", content=raw, headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert response.json()["message"]


def test_nothing_is_stored_for_a_refused_request(client):
    client.post("/recommend", json={"cutter_life": [2.0] * DEFAULT_N})
    client.post("/recommend", json={"cutter_life": full_life(), "model": "nope"})
    with client.app.state.database.reading() as session:
        assert session.query(Recommendation).count() == 0


def test_a_body_that_is_not_utf8_is_422_not_400(client):
    response = client.post(
        "/recommend", content=b"\r\x4e\xb1\xfe", headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body"]


def test_several_moves_onto_one_position_are_flagged(client):
    life = [0.2, 0.3, 0.9, 0.8, 0.7]
    body = client.post("/recommend", json={"cutter_life": life, "model": "small-crowded"}).json()
    assert body["move"] == [{"from": 2, "to": 0}, {"from": 3, "to": 1}, {"from": 4, "to": 1}]
    # Outermost first: 4 goes onto 1, then 3 takes its place.
    assert body["cutter_life_after"] == pytest.approx([0.9, 0.8, 1.0, 1.0, 1.0])
    crowded = [w for w in body["warnings"] if "moved onto position" in w]
    assert crowded == [
        "cutters 4, 3 are all moved onto position 1; only the last (from 3) stays, the others "
        "are taken out again"
    ]


def test_a_sites_own_rule_settings_give_the_baseline(make_client, tmp_path):
    settings = tmp_path / "site_rules.yaml"
    settings.write_text(
        "best: threshold\nrules:\n  threshold:\n    params: {x: 0.0, k: 0, y: 0.95}\n",
        encoding="utf-8",
    )
    client = make_client(rule_settings=settings)
    life = full_life(c7=0.0, c8=0.9)
    baseline = client.post("/recommend", json={"cutter_life": life}).json()["baseline"]
    assert baseline["policy"] == "threshold(x=0, k=0, y=0.95)"
    # y = 0.95 renews the cutter at 0.9 too; the repo's tuned rule would leave it.
    assert baseline["replace"] == [7, 8]
    assert 8 not in best_rule()(np.asarray(life)).replace


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("best: threshold\n", "no 'rules' mapping"),
        ("best: oracle\nrules: {}\n", "best: 'oracle' is not one of"),
        ("best: threshold\nrules:\n  threshold:\n    params: {y: 2}\n", "rules.threshold.params.y"),
        ("best: [\n", "cannot read rule settings"),
    ],
)
def test_a_bad_rule_settings_file_stops_the_start_with_its_reason(tmp_path, text, words):
    from fastapi.testclient import TestClient

    from app.core.config import Settings
    from app.main import create_app

    settings = tmp_path / "site_rules.yaml"
    settings.write_text(text, encoding="utf-8")
    app = create_app(
        Settings(
            models_dir=tmp_path / "models",
            database_url=f"sqlite:///{tmp_path / 'db.sqlite'}",
            rule_settings=settings,
        )
    )
    with pytest.raises(ValueError, match=re.escape(words)), TestClient(app):
        pass


def test_a_missing_rule_settings_file_is_refused(tmp_path):
    from tbmsim.policies import load_best_rule

    with pytest.raises(ValueError, match="cannot read rule settings"):
        load_best_rule(tmp_path / "nowhere.yaml")
