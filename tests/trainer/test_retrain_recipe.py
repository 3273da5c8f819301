"""``trainer retrain`` of every kind of model the trainer makes, the shipped kind (the site
recipe) first: a tiny parent on a 5-cutter site, a simulated stream of its machine in the
service's tables, the retrain on a calibrated (faster-wearing) site, the paired comparison with
the parent and ``--promote``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from recipe_support import TINY_RECIPE
from stream_support import simulate_stream, store_stream

from tbmsim.actions import Plan, apply_plan
from tbmsim.checkpoint import load_checkpoint, scan_models, write_manifest
from tbmsim.config import save_config
from tbmsim.policies import make_rule
from tbmsim.reward import reward
from tbmsim.rollout import futures_rng, sample_futures, urgency_rollout_returns
from trainer.__main__ import main
from trainer.presets import apply_overrides, load_preset
from trainer.recipe.continuation import OperatorStrokes, plan_returns, score_operator_plans
from trainer.retrain import promote, site_digest

pytest.importorskip("app.db.models", reason="the service's tables (app/db/models.py)")

MODELS = Path(__file__).resolve().parents[2] / "models"
# Every kind of model the trainer makes, each retrained below.
RETRAINED_KINDS = ("recipe", "TD3", "DDPG", "SAC", "PPO", "A2C")
SB3_SIZES = {
    "TD3": ["--set", "critic_arch=[16]", "--set", "learning_starts=50"],
    "DDPG": ["--set", "critic_arch=[16]", "--set", "learning_starts=50"],
    "SAC": ["--set", "critic_arch=[16]", "--set", "learning_starts=50"],
    "PPO": ["--set", "n_steps=64", "--set", "batch_size=32"],
    "A2C": ["--set", "n_steps=8"],
}


def _sets(settings: list[str]) -> list[str]:
    return [arg for pair in (("--set", s) for s in settings) for arg in pair]


def _kind(manifest: dict) -> str:
    return "recipe" if manifest.get("recipe") else manifest["algorithm"]


@pytest.fixture(scope="module")
def parents(tmp_path_factory, small_site_file) -> dict[str, Path]:
    """A tiny parent of each kind, on the 5-cutter site."""
    out = tmp_path_factory.mktemp("parents")
    assert main(["train", "--site", small_site_file, *_sets(TINY_RECIPE), "--test-episodes", "0",
                 "--out", str(out), "--model-id", "recipe", "--quiet"]) == 0
    for kind, sizes in SB3_SIZES.items():
        assert main(["train", "--preset", f"cpu-{kind.lower()}", "--set", "net_arch=[16]",
                     *sizes, "--site", small_site_file, "--timesteps", "128", "--eval-every",
                     "128", "--eval-episodes", "1", "--test-episodes", "0", "--out", str(out),
                     "--model-id", kind, "--quiet"]) == 0
    return {kind: out / kind for kind in RETRAINED_KINDS}


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory, small_site):
    """The site as calibrated from the machine's stream: its cutters last a tenth as long."""
    site = small_site.with_overrides(cutter_life=small_site.cutter_life * 0.1)
    path = tmp_path_factory.mktemp("calibrated") / "calibrated.yaml"
    save_config(site, path)
    return site, str(path)


@pytest.fixture(scope="module")
def stream_url(tmp_path_factory, calibrated) -> str:
    """120 strokes of that machine, every plan accepted; at an entry the operator renews every
    cutter below 0.8 (more than the recipe's rule does)."""
    url = f"sqlite:///{tmp_path_factory.mktemp('stream') / 'service.sqlite'}"
    stream = simulate_stream(calibrated[0], seed=11, strokes=120, replace_below=0.8)
    store_stream(url, "tbm-small", stream)
    return url


def test_every_kind_of_shipped_model_is_retrained_here():
    shipped = {
        _kind(json.loads(path.read_text(encoding="utf-8")))
        for path in MODELS.glob("*/manifest.json")
    }
    assert shipped and shipped <= set(RETRAINED_KINDS)


@pytest.mark.parametrize("kind", RETRAINED_KINDS)
def test_retrain_names_parent_feedback_and_site_and_compares_with_the_parent(
    kind, parents, stream_url, calibrated, tmp_path, capsys
):
    site, site_file = calibrated
    out = tmp_path / "models"
    sizing = _sets(TINY_RECIPE) if kind == "recipe" else \
        ["--timesteps", "128", "--eval-every", "128", "--eval-episodes", "1"]
    args = ["retrain", str(parents[kind]), "--feedback", stream_url, "--site", site_file,
            *sizing, "--test-episodes", "3", "--max-minutes", "5", "--out", str(out), "--quiet"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    child = load_checkpoint(out / f"{kind}-r1")
    retrained = child.manifest.retrain
    assert child.manifest.parent_model_id == kind == retrained.parent_model_id
    assert child.site_config == site
    assert retrained.site_file == site_file and retrained.site_sha256 == site_digest(site)
    assert retrained.feedback_source == stream_url
    used = json.loads((child.path / "feedback.json").read_text())["used"]
    assert retrained.feedback_ids == [row["feedback_id"] for row in used]
    assert child.manifest.feedback_rows == len(used) == 120
    # Every stroke but the last has the machine's next stroke stored.
    assert retrained.measured_next_states == 119
    versus = retrained.versus_parent
    assert versus.parent_model_id == kind and versus.episodes == 3
    assert versus.paired_difference.n == 3
    assert versus.model_mean_reward - versus.parent_mean_reward == pytest.approx(
        versus.paired_difference.mean
    )
    assert f"model - parent: {versus.paired_difference.mean:+.3f}" in printed
    assert child.manifest.evaluation is not None
    if kind in ("recipe", "PPO", "A2C"):
        # The operators' plans that scored at least the rule's were learned as demonstrations.
        scored = json.loads((child.path / "stages" / "operators.json").read_text())
        assert retrained.demonstration_ids == [r["feedback_id"] for r in scored if r["kept"]]
        assert retrained.demonstration_ids
    else:
        assert retrained.demonstration_ids == []  # they are in the replay buffer instead
    # The service's scan of a models folder (GET /models) loads it without an error.
    loaded, errors = scan_models(out)
    assert f"{kind}-r1" in loaded and not errors


def test_a_recipe_retrain_starts_from_the_parent_and_learns_from_the_operators(
    parents, stream_url, calibrated, tmp_path
):
    _, site_file = calibrated
    out = tmp_path / "models"
    assert main(["retrain", str(parents["recipe"]), "--feedback", stream_url, "--site",
                 site_file, *_sets(TINY_RECIPE), "--test-episodes", "0", "--out", str(out),
                 "--quiet"]) == 0
    folder = out / "recipe-r1"
    stages = folder / "stages"
    critic = json.loads((stages / "2-critic" / "seed-0" / "summary.json").read_text())
    actor = json.loads((stages / "3-actor" / "seed-0" / "summary.json").read_text())
    values = json.loads((stages / "4-values" / "summary.json").read_text())
    scored = json.loads((stages / "operators.json").read_text())
    assert critic["started_from_parent"] and actor["started_from_parent"]
    kept = [row["feedback_id"] for row in scored if row["kept"]]
    assert load_checkpoint(folder).manifest.retrain.demonstration_ids == kept
    assert actor["operator_demonstrations"] == len(kept) > 0
    # The operator followed a threshold rule: at some entries its plan differs from the
    # recipe's rule, and each such plan was rolled out against the rule's.
    differing = [row for row in scored if not row["same_as_rule"]]
    assert differing
    for row in differing:
        assert row["kept"] == (row["operator_return"] >= row["rule_return"])
    assert values["operator_strokes"] == 120
    assert load_checkpoint(folder).manifest.retrain.versus_parent is None


def test_sb3_options_are_refused_for_a_recipe_model(parents, stream_url, tmp_path, capsys):
    assert main(["retrain", str(parents["recipe"]), "--feedback", stream_url, "--timesteps",
                 "100", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--timesteps" in err and "site-recipe model" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "recipe-r1").exists()


def test_promote_needs_the_comparison(parents, stream_url, tmp_path, capsys):
    assert main(["retrain", str(parents["recipe"]), "--feedback", stream_url, "--promote",
                 "--test-episodes", "0", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--promote" in err and "--test-episodes must be at least 2" in err
    assert not (tmp_path / "DEFAULT").exists()


def test_promote_changes_the_default_only_when_not_worse(
    parents, stream_url, calibrated, tmp_path, capsys
):
    _, site_file = calibrated
    out = tmp_path / "models"
    out.mkdir()
    (out / "DEFAULT").write_text("someone-else\n")
    assert main(["retrain", str(parents["recipe"]), "--feedback", stream_url, "--site",
                 site_file, *_sets(TINY_RECIPE), "--test-episodes", "3", "--promote",
                 "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    child = load_checkpoint(out / "recipe-r1")
    versus = child.manifest.retrain.versus_parent
    if versus.not_worse:
        assert (out / "DEFAULT").read_text().strip() == "recipe-r1"
        assert "promoted:" in printed
    else:
        assert (out / "DEFAULT").read_text().strip() == "someone-else"
        assert "not promoted:" in printed
    # Both ways, with the interval forced: below 0 keeps the default, and says so with numbers.
    paired = versus.paired_difference
    for low, promoted in ((-0.5, False), (0.0, True)):
        (out / "DEFAULT").write_text("someone-else\n")
        forced = versus.model_copy(update={
            "paired_difference": paired.model_copy(update={"ci95_low": low, "mean": low + 0.1,
                                                           "ci95_high": low + 0.2})})
        manifest = child.manifest.model_copy(update={
            "retrain": child.manifest.retrain.model_copy(update={"versus_parent": forced})})
        write_manifest(child.path, manifest)
        done, line = promote(load_checkpoint(child.path), out)
        assert done is promoted
        expected = "recipe-r1" if promoted else "someone-else"
        assert (out / "DEFAULT").read_text().strip() == expected
        assert f"[{low:+.3f}, {low + 0.2:+.3f}]" in line
        if not promoted:
            assert "below 0" in line and "unchanged" in line


def _operators(lives: list[np.ndarray], plans: list[Plan]) -> OperatorStrokes:
    return OperatorStrokes(
        feedback_ids=list(range(1, len(lives) + 1)),
        lives=np.stack(lives),
        plans=plans,
        rewards=np.zeros(len(lives)),
        next_lives=np.stack(lives),
    )


def test_operator_plans_are_scored_on_the_same_futures_as_the_rules(small_site):
    preset = apply_overrides(load_preset("critic-plan")[1], TINY_RECIPE)
    rule = make_rule("urgency", small_site, horizon=20.0, urgency=4.0, span_bonus=0.0)
    entry = np.array([0.0, 0.6, 0.05, 0.8, 0.3])
    calm = np.array([0.9, 0.6, 0.7, 0.8, 0.5])
    everything = Plan.build(range(5))
    operators = _operators([entry, calm, entry], [rule(entry), everything, everything])
    rows = score_operator_plans(operators, rule, small_site, preset, seed=3)
    # The rule's own plan is kept without a rollout.
    assert rows[0] == {"feedback_id": 1, "same_as_rule": True, "kept": True,
                       "operator_return": None, "rule_return": None}
    # Renewing every cutter in a calm stroke costs an entry and five cutters for nothing.
    assert rows[1]["kept"] is False and rows[1]["operator_return"] < rows[1]["rule_return"]
    futures = sample_futures(small_site, futures_rng(3, entry), preset.futures,
                             preset.rollout_horizon)
    params = {"horizon": 20.0, "urgency": 4.0, "span_bonus": 0.0}
    masks = np.zeros((2, 5), dtype=bool)
    masks[0, list(everything.replace)] = True
    masks[1, list(rule(entry).replace)] = True
    direct = urgency_rollout_returns(entry, masks, futures, params, np.asarray(rule.wear),
                                     small_site, preset.terminal_price).mean(axis=1)
    assert rows[2]["operator_return"] == pytest.approx(direct[0])
    assert rows[2]["rule_return"] == pytest.approx(direct[1])
    assert rows[2]["kept"] == (direct[0] >= direct[1])


def test_a_plan_that_moves_cutters_is_priced_at_stroke_zero(small_site):
    rule = make_rule("urgency", small_site, horizon=20.0, urgency=4.0, span_bonus=0.0)
    life = np.array([0.0, 0.6, 0.05, 0.8, 0.3])
    moving = Plan.build([0], [(4, 2)])
    futures = sample_futures(small_site, np.random.default_rng(5), 6, 10)
    after = apply_plan(life, moving)
    still = urgency_rollout_returns(after.state, np.zeros((1, 5), dtype=bool), futures,
                                    {"horizon": 20.0, "urgency": 4.0, "span_bonus": 0.0},
                                    np.asarray(rule.wear), small_site, 1.0)[0]
    priced = reward(after.state, after.replaced, after.moved, False, small_site)
    unpriced = reward(after.state, [], [], False, small_site)
    np.testing.assert_allclose(
        plan_returns(life, moving, futures, rule, small_site, 1.0), still + priced - unpriced
    )
    assert priced < unpriced


def test_cloning_raises_the_likelihood_of_the_demonstrated_plans(parents, small_site):
    import torch

    from tbmsim.actions import encode
    from tbmsim.env import CutterChangingEnv
    from trainer.agents import rebuild_sb3_model
    from trainer.retrain import clone_demonstrations

    model = rebuild_sb3_model(load_checkpoint(parents["PPO"]), CutterChangingEnv(small_site),
                              seed=0)
    rng = np.random.default_rng(0)
    observations = rng.uniform(0, 1, (40, 5)).astype(np.float32)
    observations[:, 2] = 0.0
    actions = np.stack([encode(Plan.build([2]), 5)] * 40).astype(np.float32)

    def likelihood() -> float:
        with torch.no_grad():
            _, log_prob, _ = model.policy.evaluate_actions(torch.as_tensor(observations),
                                                           torch.as_tensor(actions))
        return float(log_prob.mean())

    before = likelihood()
    clone_demonstrations(model, observations, actions, steps=100, seed=1)
    assert likelihood() > before + 1.0
