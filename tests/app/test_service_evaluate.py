"""POST /evaluate: the operator's own plan scored on a state; invalid plans are 422."""

from __future__ import annotations

import numpy as np
import pytest
from app_support import SMALL_N, SMALL_SITE, full_life

from app.db.models import Recommendation
from tbmsim.actions import Move, Plan, apply_plan
from tbmsim.config import SiteConfig
from tbmsim.reward import bearing_failure, reward


def test_what_if_matches_tbmsim(client):
    life = full_life(c3=0.0, c30=0.2, c40=0.6)
    plan = Plan((3,), (Move(40, 30),))
    response = client.post(
        "/evaluate",
        json={
            "cutter_life": life,
            "replace": [3],
            "move": [{"from": 40, "to": 30}],
            "blocky_broken": [3],
        },
    )
    assert response.status_code == 200, response.text
    body = response.json()
    outcome = apply_plan(np.asarray(life), plan)
    config = SiteConfig()
    assert body["model"] == {"id": "tiny-td3", "algorithm": "TD3"}
    assert body["cutter_life_after"][30] == pytest.approx(0.6)
    assert body["cutter_life_after"][40] == 1.0
    assert body["estimated_reward"] == pytest.approx(
        reward(outcome.state, outcome.replaced, outcome.moved, False, config)
    )
    assert body["do_nothing_reward"] == pytest.approx(
        reward(np.asarray(life), [], [], bearing_failure(np.asarray(life), [3]), config)
    )
    assert body["do_nothing_reward"] == 0.0  # cutter 3 left broken: bearing failure
    assert body["replace"] == [3] and body["move"] == [{"from": 40, "to": 30}]
    assert body["enter_cutterhead"] is True
    assert body["warnings"] == []
    with client.app.state.database.reading() as session:
        assert session.query(Recommendation).count() == 0


def test_scored_with_the_named_models_site(client):
    body = client.post(
        "/evaluate", json={"cutter_life": [0.5] * SMALL_N, "model": "small-idle", "replace": [0]}
    ).json()
    w = SMALL_SITE.cutter_weights
    assert body["estimated_reward"] == pytest.approx(
        1.0 - 0.1 * w[0] / w.sum() - 0.1 / SMALL_N - 0.15
    )


def test_without_models_the_default_site_scores(make_client, tmp_path):
    client = make_client(models_dir=tmp_path / "empty")
    body = client.post("/evaluate", json={"cutter_life": full_life()}).json()
    assert body["model"] is None
    assert body["estimated_reward"] == 1.0 and body["enter_cutterhead"] is False
    assert client.post("/evaluate", json={"cutter_life": [1.0] * 5}).status_code == 422


def test_empty_plan_that_leaves_too_few_cutters_is_flagged(client):
    life = full_life(**{f"c{i}": 0.0 for i in range(10)})
    body = client.post("/evaluate", json={"cutter_life": life}).json()
    assert body["estimated_reward"] == -1.0
    assert body["good_cutters_after"] == 31
    assert any("fewer than t*n" in w and "35" in w for w in body["warnings"])


@pytest.mark.parametrize(
    ("plan", "field", "rule"),
    [
        ({"replace": [41]}, "body.replace", "outside 0..40"),
        ({"replace": [4, 4]}, "body.replace", "more than once"),
        ({"move": [{"from": 3, "to": 9}]}, "body.move", "outward move"),
        ({"move": [{"from": 3, "to": 3}]}, "body.move", "onto itself"),
        ({"move": [{"from": 50, "to": 3}]}, "body.move.from", "outside 0..40"),
        ({"replace": [9], "move": [{"from": 9, "to": 2}]}, "body.move", "both replaced and moved"),
        (
            {"move": [{"from": 9, "to": 2}, {"from": 9, "to": 1}]},
            "body.move",
            "moved more than once",
        ),
        ({"replace": [-1]}, "body.replace.0", "greater than or equal to 0"),
        ({"move": [{"from": 3}]}, "body.move.0.to", "Field required"),
        ({"move": [{"from": 3, "to": 1, "via": 2}]}, "body.move.0.via", "Extra inputs"),
    ],
)
def test_invalid_plan_is_422_naming_the_rule(client, plan, field, rule):
    response = client.post("/evaluate", json={"cutter_life": full_life(), **plan})
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert field in [".".join(str(p) for p in e["loc"]) for e in detail]
    assert rule in response.json()["message"]


def test_unknown_model_is_404(client):
    response = client.post("/evaluate", json={"cutter_life": full_life(), "model": "nope"})
    assert response.status_code == 404


def test_nan_in_plan_body_is_422(client):
    response = client.post(
        "/evaluate",
        content=b'{"cutter_life": [1.0, 1.0], "replace": [NaN]}',
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "replace", 0]
