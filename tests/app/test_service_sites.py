"""One service for several machines (issue 14): the request's ``model``, the fleet file
(``TBM_FLEET``) or the default picks the model; a cutter count no model has is a 422 listing the
counts served; a recipe-made model is compared with its own site's tuned rule and answers with
its critic's values; every plan is priced in the site's minutes."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from app_support import DEFAULT_N, SMALL_N
from recipe_support import TINY_RECIPE
from service_fixtures import app_clients

from tbmsim.checkpoint import load_checkpoint
from tbmsim.config import SiteConfig, save_config
from trainer.__main__ import main as trainer_main

SITE = SiteConfig(
    cutterhead_diameter=1.0, strokes_per_episode=40, entry_minutes=25.0,
    cutter_change_minutes=75.0, cutter_price=1000.0,
)


@pytest.fixture(scope="module")
def site_models(tmp_path_factory, models_dir: Path) -> Path:
    """The shipped-style folder of two machines: the test models (5 and 41 cutters) and a
    recipe model trained by ``python -m trainer train --site`` on a 5-cutter site."""
    root = tmp_path_factory.mktemp("site-models")
    for name in ("tiny-td3", "small-replace", "small-idle"):
        shutil.copytree(models_dir / name, root / name)
    site_file = root.parent / "tiny-site.yaml"
    save_config(SITE, site_file)
    sets = [arg for pair in (("--set", s) for s in TINY_RECIPE) for arg in pair]
    code = trainer_main([
        "train", "--site", str(site_file), *sets, "--test-episodes", "3", "--out", str(root),
        "--model-id", "site-tiny", "--quiet",
    ])
    assert code == 0
    (root / "DEFAULT").write_text("tiny-td3\n", encoding="utf-8")
    return root


@pytest.fixture
def start(site_models: Path, tmp_path: Path):
    with app_clients(site_models, f"sqlite:///{tmp_path / 'service.sqlite'}") as start:
        yield start


def _fleet(tmp_path: Path, mapping: dict) -> Path:
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(mapping), encoding="utf-8")
    return path


def _state(n: int) -> list[float]:
    life = np.linspace(0.05, 1.0, n)
    life[-1] = 0.0
    return [float(v) for v in life]


def test_the_request_model_the_fleet_and_the_default_pick_the_model(start, tmp_path):
    client = start(fleet=_fleet(tmp_path, {"TBM-S": "small-idle", "TBM-R": "site-tiny"}))
    small = {"cutter_life": _state(SMALL_N)}
    by_fleet = client.post("/recommend", json={**small, "tbm_id": "TBM-S", "stroke": 1})
    assert by_fleet.status_code == 200, by_fleet.text
    assert by_fleet.json()["model"]["id"] == "small-idle"
    assert client.post("/recommend", json={**small, "tbm_id": "TBM-R"}).json()["model"][
        "id"] == "site-tiny"
    # The request's model wins over the fleet.
    named = client.post("/recommend", json={**small, "tbm_id": "TBM-S", "model": "small-replace"})
    assert named.json()["model"]["id"] == "small-replace"
    # A machine the fleet does not know gets the default (41 cutters).
    default = client.post("/recommend", json={"cutter_life": _state(DEFAULT_N), "tbm_id": "X"})
    assert default.status_code == 200 and default.json()["model"]["id"] == "tiny-td3"


def test_a_cutter_count_no_loaded_model_has_is_a_422_listing_the_counts(start):
    client = start()
    answer = client.post("/recommend", json={"cutter_life": _state(47), "tbm_id": "TBM-9"})
    assert answer.status_code == 422
    (error,) = answer.json()["detail"]
    assert error["loc"] == ["body", "cutter_life"]
    assert error["msg"].startswith("expected 41 values (model tiny-td3 has 41 cutters), got 47")
    assert "serve 5 (site-tiny, small-idle, small-replace); 41 (tiny-td3) cutters" in error["msg"]
    assert "TBM_FLEET" in error["msg"]


def test_a_fleet_naming_a_model_that_is_not_loaded_stops_the_start(start, tmp_path):
    with pytest.raises(ValueError, match="TBM-9: model 'site-9m' is not loaded"):
        start(fleet=_fleet(tmp_path, {"TBM-9": "site-9m"}))
    bad = tmp_path / "list.yaml"
    bad.write_text("- site-tiny\n", encoding="utf-8")
    with pytest.raises(ValueError, match="must be a mapping of TBM id to model id"):
        start(fleet=bad)


def test_a_recipe_model_is_compared_with_its_site_rule_by_its_critic(start, site_models):
    checkpoint = load_checkpoint(site_models / "site-tiny")
    client = start()
    answer = client.post("/recommend", json={"cutter_life": _state(SMALL_N), "model": "site-tiny"})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["baseline"]["policy"] == checkpoint.baseline_rule.name
    values = body["values"]
    assert set(values) == {"model", "baseline", "do_nothing", "value_margin"}
    assert values["value_margin"] == checkpoint.manifest.value_margin
    observation = checkpoint.observe(np.asarray(_state(SMALL_N)))
    assert values["model"] == pytest.approx(body["q_value"], rel=1e-5)
    assert values["model"] == pytest.approx(checkpoint.q_value(observation, _encode(body)))
    lead = values["baseline"] - values["model"]
    differ = (body["replace"], body["move"]) != (body["baseline"]["replace"],
                                                 body["baseline"]["move"])
    by_value = [w for w in body["warnings"] if w.startswith("the critic values")]
    # Values, not one stroke's reward, compare the plans: no one-stroke note is ever given.
    assert not [w for w in body["warnings"] if "on this state, more than" in w]
    if differ and lead > values["value_margin"]:
        assert body["recommended_source"] == "baseline" and by_value
    else:
        assert not by_value
        assert body["recommended_source"] == "model" or body["warnings"]
    # A model without a trained critic has no values.
    plain = client.post("/recommend", json={"cutter_life": _state(SMALL_N),
                                            "model": "small-replace"})
    assert plain.json()["values"] is None


def _encode(body: dict) -> np.ndarray:
    from tbmsim.actions import Plan, encode

    moves = [(m["from"], m["to"]) for m in body["move"]]
    return encode(Plan.build(replace=body["replace"], moves=moves), SMALL_N)


def test_every_plan_is_priced_in_the_site_minutes(start):
    client = start()
    life = _state(SMALL_N)
    body = client.post("/recommend", json={"cutter_life": life, "model": "site-tiny"}).json()
    for plan in (body, body["baseline"]):
        changed = len(plan["replace"]) + len(plan["move"])
        assert plan["cutters_changed"] == changed
        assert plan["downtime_minutes"] == (25.0 + 75.0 * changed if changed else 0.0)
        assert plan["cutter_cost"] == 1000.0 * changed
    # The test site gives no minutes: no downtime figures, the count stays.
    replace = client.post("/recommend", json={"cutter_life": life, "model": "small-replace"})
    assert replace.json()["cutters_changed"] == 1
    assert replace.json()["downtime_minutes"] is None and replace.json()["cutter_cost"] is None
    what_if = client.post("/evaluate", json={"cutter_life": life, "model": "site-tiny",
                                             "replace": [4]})
    assert what_if.status_code == 200, what_if.text
    what_if = what_if.json()
    assert what_if["cutters_changed"] == 1 and what_if["downtime_minutes"] == 100.0
