"""``trainer calibrate``: a machine's stored strokes give its cutter life and blocky break rate
(issue 15). Streams are simulated with known parameters (tests/trainer/stream_support.py) and
stored as the service stores them; one goes through the service itself."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from stream_support import simulate_stream, store_stream

from tbmsim.config import SiteConfig, load_config, save_config
from trainer.__main__ import main
from trainer.calibrate import calibrate_stream, read_stream

pytest.importorskip("app.db.models", reason="the service's tables (app/db/models.py)")


def _stored(tmp_path: Path, site: SiteConfig, seed: int, strokes: int = 1000, **options) -> str:
    stream_options = {k: options.pop(k) for k in ("penetration", "thrust") if k in options}
    stream = simulate_stream(site, seed, strokes, **stream_options)
    url = f"sqlite:///{tmp_path / f'stream-{seed}.sqlite'}"
    store_stream(url, "TBM-1", stream, **options)
    return url


def _true_events(site: SiteConfig, seed: int, strokes: int = 1000) -> int:
    """Strokes whose blocky event the stream can show: all but the last stroke's."""
    stream = simulate_stream(site, seed, strokes)
    return sum(1 for s in stream[1:] if s.true_broken)


@pytest.mark.parametrize(
    ("life", "seed", "reported"),
    [(150_000, 6, False), (250_000, 2, True), (400_000, 3, False)],
)
def test_the_life_comes_out_within_5_percent_from_1000_strokes_with_penetration(
    tmp_path, life, seed, reported
):
    site = SiteConfig(cutter_life=life)
    url = _stored(tmp_path, site, seed, report_broken=reported)
    cal = calibrate_stream(read_stream(url, "TBM-1"), "TBM-1", SiteConfig())
    assert cal.method == "penetration" and cal.pairs == cal.pairs_with_penetration == 999
    assert cal.cutter_life.value == pytest.approx(life, rel=0.05)
    # No measurement noise in the simulation: the fit is exact to float32 rounding.
    assert cal.cutter_life.value == pytest.approx(life, rel=1e-3)
    assert cal.cutter_life.low <= life <= cal.cutter_life.high
    assert cal.site.cutter_life == round(cal.cutter_life.value)
    # Every break is found, reported in blocky_broken or not (inferred from the lives).
    assert cal.blocky_events == _true_events(site, seed)
    assert cal.blocky_rate_scale.low <= 1.0 <= cal.blocky_rate_scale.high


@pytest.mark.parametrize(("scale", "seed", "thrust"), [(2.5, 4, True), (2.5, 4, False),
                                                       (0.5, 5, True)])
def test_the_blocky_rate_comes_out_against_the_streams_own_ground(tmp_path, scale, seed, thrust):
    site = SiteConfig(cutter_life=200_000, blocky_rate_scale=scale)
    url = _stored(tmp_path, site, seed, thrust=thrust)
    cal = calibrate_stream(read_stream(url, "TBM-1"), "TBM-1", SiteConfig())
    assert cal.blocky_rate_scale.low <= scale <= cal.blocky_rate_scale.high
    assert cal.blocky_rate_scale.value == pytest.approx(scale, rel=0.3)
    assert cal.site.blocky_rate_scale == round(cal.blocky_rate_scale.value, 3)


def test_without_penetration_it_measures_the_wear_and_bounds_the_life(tmp_path):
    life = 250_000
    site = SiteConfig(cutter_life=life)
    url = _stored(tmp_path, site, 7, penetration=False)
    cal = calibrate_stream(read_stream(url, "TBM-1"), "TBM-1", SiteConfig())
    assert cal.method == "wear only" and cal.pairs_with_penetration == 0
    stream = simulate_stream(site, 7, 1000)
    rotations = [site.stroke_length / (s.penetration / 1000) for s in stream[1:]]
    true_wear = np.mean(rotations) * site.rolling_distances[-1] / life
    # Pooled over the strokes, weighted by the cutters left above 0 in each: within 1%.
    assert cal.wear_per_stroke.value == pytest.approx(true_wear, rel=1e-2)
    # The life rests on the base site's ground model: wide, but it holds the truth here.
    assert cal.cutter_life.low <= life <= cal.cutter_life.high
    assert cal.cutter_life.high / cal.cutter_life.low > 2
    assert any("no penetration" in note for note in cal.notes)


def test_the_cli_writes_a_site_that_train_takes(tmp_path, capsys):
    url = _stored(tmp_path, SiteConfig(cutter_life=180_000), 2, strokes=400)
    base = SiteConfig(entry_minutes=25.0, cutter_price=800.0)
    save_config(base, tmp_path / "base.yaml")
    out = tmp_path / "sites" / "tbm-1.yaml"
    args = ["calibrate", "--feedback", url, "--tbm-id", "TBM-1", "--site",
            str(tmp_path / "base.yaml"), "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "cutter_life: 180,0" in printed and f"wrote {out}" in printed
    site = load_config(out)
    assert site.cutter_life == pytest.approx(180_000, rel=1e-3)
    assert site.entry_minutes == 25.0 and site.cutter_price == 800.0
    assert out.read_text().startswith("# site calibrated by python -m trainer calibrate")
    from trainer.__main__ import build_parser

    # ``train --site`` and ``retrain --site`` read the file as any site YAML.
    assert build_parser().parse_args(["train", "--site", str(out)]).site == str(out)


def _refused(capsys, url: str, *extra: str) -> str:
    out = Path(url.removeprefix("sqlite:///")).with_suffix(".yaml")
    assert main(["calibrate", "--feedback", url, "--tbm-id", "TBM-1", "--out", str(out),
                 *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("python -m trainer calibrate: error: ")
    assert not out.exists()
    return err


def _execute(url: str, sql: str, *params) -> None:
    with sqlite3.connect(url.removeprefix("sqlite:///")) as conn:
        conn.execute(sql, params)


def test_a_short_stream_is_refused(tmp_path, capsys):
    url = _stored(tmp_path, SiteConfig(), 1, strokes=60)
    assert "'TBM-1' has 60 strokes stored; calibrate needs at least 101" in _refused(capsys, url)
    assert "no strokes of 'nobody'" in _refused(capsys, url, "--tbm-id", "nobody")


def test_a_stream_with_a_gap_is_refused(tmp_path, capsys):
    url = _stored(tmp_path, SiteConfig(), 1, strokes=200)
    _execute(url, "DELETE FROM feedback WHERE recommendation_id IN "
                  "(SELECT id FROM recommendations WHERE stroke IN (41, 42))")
    _execute(url, "DELETE FROM recommendations WHERE stroke IN (41, 42)")
    assert "has a gap: strokes 41 to 42 are missing" in _refused(capsys, url)


def test_a_stream_that_contradicts_itself_is_refused(tmp_path, capsys):
    site = SiteConfig(cutter_life=150_000)
    stream = simulate_stream(site, 1, 200)
    entry = next(s for s in stream if s.plan.replace)
    url = _stored(tmp_path, site, 1, strokes=200)
    # The operator says nothing was done where cutters were renewed: the next stroke's lives
    # are higher than the plan "carried out" allows.
    _execute(url, "UPDATE feedback SET decision = 'rejected' WHERE recommendation_id = "
                  "(SELECT id FROM recommendations WHERE stroke = ?)", entry.stroke)
    err = _refused(capsys, url)
    assert f"contradicts itself: from stroke {entry.stroke} to {entry.stroke + 1} cutter" in err
    assert "decision rejected" in err


def test_a_cutter_reported_broken_with_life_is_refused(tmp_path, capsys):
    url = _stored(tmp_path, SiteConfig(), 1, strokes=200)
    _execute(url, "UPDATE recommendations SET blocky_broken = '[3]' WHERE stroke = 50")
    assert "stroke 50 reports cutter 3 broken by blocky rock" in _refused(capsys, url)


def test_another_cutterhead_and_a_missing_database_are_refused(tmp_path, capsys):
    url = _stored(tmp_path, SiteConfig(), 1, strokes=200)
    small = tmp_path / "small.yaml"
    save_config(SiteConfig(cutterhead_diameter=1.0), small)
    assert "reports 41 cutters, the site has 5 (--site)" in _refused(capsys, url, "--site",
                                                                     str(small))
    missing = f"sqlite:///{tmp_path / 'absent.sqlite'}"
    assert "no SQLite database at" in _refused(capsys, missing)


def test_what_was_done_follows_the_decision_in_force(tmp_path):
    """A 'modified' decision's performed plan is what was done, and a correction supersedes
    the decision it corrects: the stream is then consistent and the life as before."""
    site = SiteConfig(cutter_life=150_000)
    url = _stored(tmp_path, site, 1, strokes=300)
    stream = simulate_stream(site, 1, 300)
    entry = next(s for s in stream if s.plan.replace)
    performed = json.dumps({"replace": list(entry.plan.replace), "move": []})
    # The stored recommendation said "nothing"; the operator did the rule's plan.
    _execute(url, "UPDATE recommendations SET \"replace\" = '[]' WHERE stroke = ?", entry.stroke)
    _execute(url, "UPDATE feedback SET decision = 'modified', performed = ? WHERE "
                  "recommendation_id = (SELECT id FROM recommendations WHERE stroke = ?)",
             performed, entry.stroke)
    later = next(s for s in stream if s.plan.replace and s.stroke > entry.stroke)
    # A wrong first decision on a later entry, corrected to what was done.
    _execute(url, "UPDATE feedback SET decision = 'rejected' WHERE recommendation_id = "
                  "(SELECT id FROM recommendations WHERE stroke = ?)", later.stroke)
    _execute(url, "INSERT INTO feedback (recommendation_id, decision, created_at, corrects) "
                  "SELECT recommendation_id, 'accepted', created_at, id FROM feedback WHERE "
                  "recommendation_id = (SELECT id FROM recommendations WHERE stroke = ?)",
             later.stroke)
    strokes = read_stream(url, "TBM-1")
    assert strokes[entry.stroke].decision == "modified"
    assert strokes[later.stroke].decision == "accepted"
    cal = calibrate_stream(strokes, "TBM-1", SiteConfig())
    assert cal.cutter_life.value == pytest.approx(150_000, rel=1e-3)


def _idle_checkpoint(root: Path) -> Path:
    """A 41-cutter TD3 whose actor never acts: the service then advises the rule's plan where
    that scores more, and the machine follows whichever is advised."""
    import torch
    from service_fixtures import SpacesOnly
    from stable_baselines3 import TD3

    from trainer.agents import save_checkpoint

    n = SiteConfig().n_cutters
    model = TD3("MlpPolicy", SpacesOnly(n), policy_kwargs={"net_arch": [16]}, seed=0,
                device="cpu")
    with torch.no_grad():
        model.policy.actor.mu[-2].weight.zero_()
        model.policy.actor.mu[-2].bias.fill_(-5.0)
    save_checkpoint(model, root / "idle", model_id="idle", net_arch=[16], activation="relu",
                    site_config=SiteConfig().model_dump(), preset={"algorithm": "TD3"},
                    preset_name="test-tiny", seeds=[0], timesteps=0)
    (root / "DEFAULT").write_text("idle\n", encoding="utf-8")
    return root


def test_a_machine_streaming_through_the_service_is_calibrated(tmp_path):
    """Issue 15's "done when": a machine whose cutters wear faster than the default site's
    streams 1000 strokes with its penetration and thrust through POST /recommend, follows and
    accepts the advised plans, retries a stroke and sends a stale one and a changed one, with
    the key of a service run with TBM_API_KEY. The history stays one row per stroke, and
    calibrate finds its cutter life."""
    from service_fixtures import app_clients

    from tbmsim.actions import plan_from_json
    from tbmsim.env import CutterChangingEnv

    life_m, first = 160_000, 100
    env = CutterChangingEnv(SiteConfig(cutter_life=life_m))
    url = f"sqlite:///{tmp_path / 'service.sqlite'}"
    statuses: dict[str, list[int]] = {"retry": [], "stale": [], "changed": []}
    key = "calibrate-key-1"
    with app_clients(_idle_checkpoint(tmp_path / "models"), url) as start:
        # Keyed, as a shared service runs (issue 20): the machine sends the key with every call.
        client = start(api_key=key)
        refused = client.post("/recommend", json={"cutter_life": [1.0] * env.n_cutters,
                                                  "tbm_id": "FAST-1", "stroke": first})
        assert refused.status_code == 401
        client.headers["X-API-Key"] = key
        life, _ = env.reset(seed=11)
        info: dict = {}
        modified = 0
        for k in range(1000):
            body = {"cutter_life": [float(v) for v in life], "tbm_id": "FAST-1",
                    "stroke": first + k,
                    "blocky_broken": [int(i) for i in info.get("blocky_broken", [])]}
            if info:
                body |= {"penetration": float(info["penetration"]),
                         "thrust": float(info["thrust"])}
            reply = client.post("/recommend", json=body)
            assert reply.status_code == 200, reply.text
            answer = reply.json()
            if k == 500:  # a retry after a timeout: the same answer, nothing new stored
                again = client.post("/recommend", json=body)
                statuses["retry"].append(again.status_code)
                assert again.json()["recommendation_id"] == answer["recommendation_id"]
                changed = client.post("/recommend", json={**body, "blocky_broken": [0, 1]})
                statuses["changed"].append(changed.status_code)
                stale = client.post("/recommend", json={**body, "stroke": first - 1})
                statuses["stale"].append(stale.status_code)
            # The machine carries out the advised plan: the model's is 'accepted', the rule's
            # (where the service advises it and it differs) is 'modified' with that plan.
            advised = answer["baseline"] if answer["recommended_source"] == "baseline" else answer
            performed = {"replace": advised["replace"], "move": advised["move"]}
            plan = plan_from_json(performed)
            feedback = {"recommendation_id": answer["recommendation_id"], "decision": "accepted"}
            if performed != {"replace": answer["replace"], "move": answer["move"]}:
                feedback |= {"decision": "modified", "performed": performed}
                modified += 1
            decision = client.post("/feedback", json=feedback)
            assert decision.status_code == 201, decision.text
            life, _, _, _, info = env.step_plan(plan)
        history = client.get("/history/latest", params={"tbm_id": "FAST-1"})
        assert history.status_code == 200
    assert statuses == {"retry": [200], "stale": [409], "changed": [409]}
    assert modified > 0  # the idle model is overruled by the rule at the entries
    with sqlite3.connect(tmp_path / "service.sqlite") as conn:
        strokes = [s for (s,) in conn.execute(
            "SELECT stroke FROM recommendations WHERE tbm_id = 'FAST-1' ORDER BY stroke")]
    assert strokes == list(range(first, first + 1000))

    out = tmp_path / "fast-1.yaml"
    assert main(["calibrate", "--feedback", url, "--tbm-id", "FAST-1", "--out", str(out)]) == 0
    assert load_config(out).cutter_life == pytest.approx(life_m, rel=0.05)
