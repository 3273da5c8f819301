"""The ``critic_plan`` observation feature: the rule with each entry's plan chosen by a small
candidate critic (``tbmsim.candidates``), rebuilt from the manifest and the critic's weights in
the checkpoint folder; a critic file that is not what the manifest says is refused at load."""

from __future__ import annotations

import copy
import json
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from manifest_support import manifest_fields, save_tiny_td3

from tbmsim.actions import Plan
from tbmsim.candidates import CandidateCritic, CriticRule, candidate_plans, family_names
from tbmsim.checkpoint import (
    CheckpointError,
    Manifest,
    build_observation,
    load_checkpoint,
    site_mean_wear,
)
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.policies import UrgencyRule, make_rule

torch.set_num_threads(1)

RULE = {"kind": "urgency", "params": {"horizon": 50.0, "urgency": 4.0, "span_bonus": 25.0}}
FEATURES = ["cutter_life", "rule_plan", "critic_plan"]
INPUTS = ("cutter_life", "rule_plan", "strokes_left")
LEVELS = {"horizons": [25.0, 100.0], "span_horizons": [300.0], "life_levels": [0.5]}
FAMILIES = family_names(**LEVELS)


@pytest.fixture(scope="module")
def site() -> SiteConfig:
    return SiteConfig(cutterhead_diameter=1.0, strokes_per_episode=40)  # 5 cutters


def _critic(n_cutters: int, advantage: dict[str, float], seed: int = 0) -> CandidateCritic:
    """A critic whose prediction is ``advantage`` per family whatever the state (unnamed: -1),
    plus a little state dependence so its inputs are really read."""
    torch.manual_seed(seed)
    critic = CandidateCritic(n_cutters * len(INPUTS), len(FAMILIES), hidden=8)
    with torch.no_grad():
        critic.net[-1].weight.mul_(1e-6)
        critic.net[-1].bias.copy_(torch.tensor([advantage.get(f, -1.0) for f in FAMILIES]))
    return critic


def _critic_rule(site: SiteConfig, critic: CandidateCritic, margin: float) -> CriticRule:
    rule = make_rule(RULE["kind"], site, **RULE["params"])
    wear = site_mean_wear(site)
    return CriticRule(
        rule,
        critic,
        FAMILIES,
        margin=margin,
        wear=wear,
        input_features=INPUTS,
        critic_inputs=lambda life, plan: build_observation(
            INPUTS, life, wear=wear, rule=lambda _: plan
        ),
        **LEVELS,
    )


def _entry_state() -> np.ndarray:
    # Cutter 40 at 0 forces an entry; 39 fails within the rule's urgency horizon and within 25
    # strokes at mean wear; 5 is below half life but lasts over 100 strokes at mean wear.
    life = np.ones(41)
    life[40] = 0.0
    life[39] = 0.001
    life[5] = 0.3
    return life


def test_candidates_start_with_the_rules_plan_and_are_distinct():
    rule = UrgencyRule(**RULE["params"])
    life = _entry_state()
    candidates = candidate_plans(life, rule(life), np.asarray(rule.wear), **LEVELS)
    assert candidates[0].name == "rule" and candidates[0].plan == rule(life)
    plans = [c.plan.replace for c in candidates]
    assert len(set(plans)) == len(plans)
    names = [c.name for c in candidates[1:]]
    assert set(names) <= set(FAMILIES)
    by_name = {c.name: c.plan for c in candidates}
    assert by_name["broken"] == Plan((40,))
    assert by_name["life<0.5"].replace == (5, 39, 40)


def _candidates_one_by_one(life, rule_plan, wear, horizons, span_horizons, life_levels, fills=()):
    """The families spelled out one at a time, as their docstring words them."""
    zero = life <= 0
    with np.errstate(divide="ignore", invalid="ignore"):  # 0/0 of a still cutter at 0
        left = np.where(zero, 0.0, life / wear)
    at_zero = np.flatnonzero(zero)
    inside = np.zeros(len(life), dtype=bool)
    if len(at_zero):
        inside[at_zero[0] : at_zero[-1] + 1] = True
    else:
        inside[:] = True
    families = [("broken", zero)]
    families += [(f"fails<{h:g}", zero | (left < h)) for h in horizons]
    families += [(f"span fails<{h:g}", zero | (inside & (left < h))) for h in span_horizons]
    families += [(f"life<{v:g}", zero | (life < v)) for v in life_levels]
    for soon, within in fills:
        base = zero | (left < soon)
        covered = np.zeros(len(life), dtype=bool)
        if base.any():
            first, last = np.flatnonzero(base)[[0, -1]]
            covered[first : last + 1] = True
        families.append((f"fails<{soon:g} fill<{within:g}", base | (covered & (left < within))))
    out, seen = [("rule", rule_plan)], [rule_plan]
    for name, mask in families:
        plan = Plan(tuple(int(i) for i in range(len(life)) if mask[i]))
        if plan not in seen:
            seen.append(plan)
            out.append((name, plan))
    return out


@pytest.mark.parametrize(
    "levels",
    [
        LEVELS,
        {"horizons": [], "span_horizons": [], "life_levels": []},
        {**LEVELS, "fills": [(3.0, 60.0), (25.0, 100.0)]},
    ],
)
@pytest.mark.parametrize("still", [False, True])
def test_candidates_match_the_families_spelled_out_one_by_one(levels, still):
    rule = UrgencyRule(**RULE["params"])
    wear = np.array(rule.wear)
    if still:
        wear[[0, 7, 40]] = 0.0  # cutters that never wear last forever
    rng = np.random.default_rng(11)
    for _ in range(300):
        life = rng.random(41) ** rng.uniform(0.3, 4.0)
        life[rng.random(41) < 0.05] = 0.0
        ours = [(c.name, c.plan) for c in candidate_plans(life, rule(life), wear, **levels)]
        assert ours == _candidates_one_by_one(life, rule(life), wear, **levels)


def test_the_critic_rule_takes_a_candidate_only_above_the_margin():
    site = SiteConfig()
    life = _entry_state()
    rule = make_rule(RULE["kind"], site, **RULE["params"])
    taken = _critic_rule(site, _critic(41, {"life<0.5": 0.05, "broken": 0.02}), margin=0.01)
    assert taken(life).replace == (5, 39, 40)
    assert taken.overruled == 1
    # The best family's gain is below the margin: the rule's plan stands.
    kept = _critic_rule(site, _critic(41, {"life<0.5": 0.05}), margin=0.1)
    assert kept(life) == rule(life)
    # No cutter at 0: the rule waits, and the critic is not asked.
    calm = np.full(41, 0.7)
    assert taken(calm) == rule(calm) == Plan()
    assert taken.overruled == 1
    # The feature block is where that plan acts.
    block = build_observation(["critic_plan"], np.stack([life, calm]), critic=taken)
    np.testing.assert_array_equal(np.flatnonzero(block[0]), [5, 39, 40])
    assert not block[1].any()
    with pytest.raises(ValueError, match="critic_plan needs the critic"):
        build_observation(["critic_plan"], life)


@pytest.mark.parametrize("margin", [-1.0, 0.0, 0.05])
def test_the_critic_rules_plan_is_the_best_scored_candidate_above_the_margin(margin):
    """plan_given builds only the chosen family's plan; it must be the choice that
    scored_candidates' full list gives."""
    site = SiteConfig()
    chooser = _critic_rule(site, _critic(41, {}, seed=3), margin=margin)
    with torch.no_grad():  # advantages that depend on the state, so the choice varies
        for layer in chooser.critic.net:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.normal_(0.0, 1.0)
                layer.bias.normal_(0.0, 0.1)
    rng = np.random.default_rng(8)
    chosen = set()
    for _ in range(300):
        life = rng.random(41) ** rng.uniform(0.3, 4.0)
        life[rng.random(41) < 0.05] = 0.0
        life[rng.integers(41)] = 0.0  # an entry: the critic is asked
        scored = chooser.scored_candidates(life)
        best = max(range(1, len(scored)), key=lambda k: scored[k][1], default=None)
        expected = scored[0][0]
        if best is not None and scored[best][1] > margin:
            expected = scored[best][0]
        assert chooser(life) == expected.plan
        chosen.add(expected.name)
    assert len(chosen) > 2, chosen


def test_families_must_match_the_candidates():
    with pytest.raises(ValueError, match="do not match the candidates"):
        CriticRule(
            UrgencyRule(**RULE["params"]),
            _critic(41, {}),
            FAMILIES[:-1],
            margin=0.0,
            wear=np.ones(41),
            input_features=INPUTS,
            critic_inputs=lambda life, plan: life,
            **LEVELS,
        )


def _feature_critic(**changes) -> dict:
    return {
        "weights_file": "critic.pt",
        "weights_sha256": "1" * 64,
        "input_features": list(INPUTS),
        "families": FAMILIES,
        "hidden": 8,
        "margin": 0.01,
        **LEVELS,
        **changes,
    }


@pytest.mark.parametrize(
    ("features", "extra", "message"),
    [
        (FEATURES, {"feature_rule": RULE}, "feature_critic: the critic_plan feature needs"),
        (FEATURES, {"feature_critic": _feature_critic()}, "feature_rule: the rule_plan feature"),
        (
            ["cutter_life", "critic_plan"],
            {"feature_critic": _feature_critic()},
            "feature_rule: the critic_plan feature needs",
        ),
        (
            ["cutter_life", "rule_plan"],
            {"feature_rule": RULE, "feature_critic": _feature_critic()},
            "feature_critic: given, but no observation feature uses it",
        ),
        (
            FEATURES,
            {"feature_rule": RULE, "feature_critic": _feature_critic(families=FAMILIES[::-1])},
            "do not match the candidates",
        ),
        (
            FEATURES,
            {"feature_rule": RULE, "feature_critic": _feature_critic(input_features=FEATURES)},
            "'critic_plan' cannot feed the critic",
        ),
        (
            FEATURES,
            {
                "feature_rule": RULE,
                "feature_critic": _feature_critic(input_features=["wear_last_stroke"]),
            },
            "'wear_last_stroke' cannot feed the critic",
        ),
        (
            FEATURES,
            {"feature_rule": RULE, "feature_critic": _feature_critic(weights_file="policy.pt")},
            "must differ from weights_file",
        ),
        (
            FEATURES,
            {"feature_rule": RULE, "feature_critic": _feature_critic(margin=float("nan"))},
            "margin",
        ),
        (
            FEATURES,
            {"feature_rule": RULE, "feature_critic": _feature_critic(weights_file="../x.pt")},
            "weights_file",
        ),
    ],
)
def test_the_manifest_names_the_critic_exactly_when_the_feature_is_used(features, extra, message):
    with pytest.raises(ValueError, match=message):
        Manifest.model_validate(manifest_fields(features, **extra))


def test_a_complete_manifest_validates():
    fields = manifest_fields(FEATURES, feature_rule=RULE, feature_critic=_feature_critic())
    assert Manifest.model_validate(fields).feature_critic.families == FAMILIES


class _CriticObserved(gym.ObservationWrapper):
    def __init__(self, env: CutterChangingEnv, rule, critic_rule) -> None:
        super().__init__(env)
        self.rule, self.critic_rule = rule, critic_rule
        self.observation_space = spaces.Box(0.0, 1.0, (3 * env.config.n_cutters,), np.float32)

    def observation(self, observation):
        return build_observation(FEATURES, observation, rule=self.rule, critic=self.critic_rule)


def _save(site: SiteConfig, folder):

    critic_rule = _critic_rule(site, _critic(site.n_cutters, {"life<0.5": 0.05}), margin=0.01)
    env = _CriticObserved(CutterChangingEnv(config=site), critic_rule.rule, critic_rule)
    model, checkpoint = save_tiny_td3(
        env,
        folder,
        site,
        "tiny-critic-plan",
        critic=critic_rule,
        observation_features=FEATURES,
        feature_rule=RULE,
    )
    return model, env, critic_rule, checkpoint


def _states(n: int, count: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(count):
        life = rng.random(n)
        life[rng.integers(n)] = 0.0
        life[rng.integers(n)] = rng.choice([0.0005, 0.3])
        states.append(life)
    return states


def test_a_checkpoint_rebuilds_its_critic_from_its_own_folder(site, tmp_path):
    model, env, critic_rule, _ = _save(site, tmp_path / "m")
    assert (tmp_path / "m" / "critic.pt").is_file()
    checkpoint = load_checkpoint(tmp_path / "m")
    rebuilt = checkpoint.feature_critic
    assert rebuilt.describe() == critic_rule.describe()
    for key, value in critic_rule.critic.state_dict().items():
        torch.testing.assert_close(rebuilt.critic.state_dict()[key], value, rtol=0, atol=0)
    differs = 0
    for life in _states(5, 40, seed=3):
        assert rebuilt(life) == critic_rule(life)
        differs += rebuilt(life) != critic_rule.rule(life)
        obs = checkpoint.observe(life)
        np.testing.assert_array_equal(obs, env.observation(life))
        theirs, _ = model.predict(obs, deterministic=True)
        np.testing.assert_array_equal(checkpoint.predict(obs), theirs)
    assert differs > 0  # the critic overrules the rule on some of these states


def _manifest(folder):
    return json.loads((folder / "manifest.json").read_text())


def _write(folder, manifest) -> None:
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_a_changed_critic_file_is_refused(site, tmp_path):
    _save(site, tmp_path / "m")
    path = tmp_path / "m" / "critic.pt"
    path.write_bytes(path.read_bytes() + b"\0")
    with pytest.raises(CheckpointError, match="critic.pt: sha256 .* does not match"):
        load_checkpoint(tmp_path / "m")
    path.unlink()
    with pytest.raises(CheckpointError, match="critic.pt: no such file"):
        load_checkpoint(tmp_path / "m")


class _Payload:
    def __reduce__(self):
        return (print, ("unpickled a user's file",))


def test_a_pickled_critic_is_never_unpickled(site, tmp_path, capsys):
    import hashlib

    _save(site, tmp_path / "m")
    path = tmp_path / "m" / "critic.pt"
    torch.save({"net.0.weight": _Payload()}, path)
    manifest = _manifest(tmp_path / "m")
    manifest["feature_critic"]["weights_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    _write(tmp_path / "m", manifest)
    with pytest.raises(CheckpointError, match="refused by torch.load weights_only"):
        load_checkpoint(tmp_path / "m")
    assert "unpickled" not in capsys.readouterr().out
    with path.open("wb") as handle:
        pickle.dump([1, 2], handle, protocol=2)  # a plain pickle of no tensors at all
    manifest["feature_critic"]["weights_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    _write(tmp_path / "m", manifest)
    with pytest.raises(CheckpointError, match="critic.pt"):
        load_checkpoint(tmp_path / "m")


def test_critic_weights_that_do_not_fit_the_manifest_are_refused(site, tmp_path):
    _save(site, tmp_path / "m")
    manifest = _manifest(tmp_path / "m")
    manifest["feature_critic"]["hidden"] = 16
    _write(tmp_path / "m", manifest)
    with pytest.raises(CheckpointError, match="critic weights do not match the manifest"):
        load_checkpoint(tmp_path / "m")


def _module_forward(critic_rule: CriticRule) -> CriticRule:
    """The same rule-with-critic scoring its candidates with the torch module itself."""
    reference = copy.copy(critic_rule)

    def predict(features: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return critic_rule.critic(torch.as_tensor(features, dtype=torch.float32)).numpy()

    reference.predict = predict
    return reference


def _entry_states(config: SiteConfig, rule, seeds: range) -> list[np.ndarray]:
    """Every entry state of rule-driven episodes (where the critic is asked)."""
    env = CutterChangingEnv(config=config)
    states = []
    for seed in seeds:
        life, _ = env.reset(seed=seed)
        for _ in range(config.strokes_per_episode):
            state = np.asarray(life, dtype=np.float64)
            if state.min() <= 0.0:
                states.append(state)
            life, *_ = env.step_plan(rule(state))
    return states


def test_the_numpy_forward_picks_the_modules_plans(site):
    """CriticRule scores candidates with numpy (a request's one state costs less than torch's
    per-operation dispatch): the same plans as the module on every state, the tiny test critic
    and the shipped default's."""
    tiny = _critic_rule(site, _critic(site.n_cutters, {"life<0.5": 0.05}, seed=4), margin=0.01)
    shipped = load_checkpoint(Path(__file__).resolve().parents[2] / "models" / "critic-plan-0")
    cases = [
        (tiny, _states(5, 300, seed=8)),
        (
            shipped.feature_critic,
            _entry_states(shipped.site_config, shipped.feature_rule, range(1_000_000, 1_000_003))
            + _states(shipped.n_cutters, 300, seed=9),
        ),
    ]
    for critic_rule, states in cases:
        reference = _module_forward(critic_rule)
        overruled = 0
        for life in states:
            plan = critic_rule(life)
            assert plan == reference(life)
            overruled += plan != critic_rule.rule(life)
            inputs = critic_rule.critic_inputs(life, critic_rule.rule(life))
            np.testing.assert_allclose(
                critic_rule.predict(inputs), reference.predict(inputs), rtol=0, atol=1e-5
            )
        assert overruled > 0  # the comparison covers states where the critic decides


def test_the_shared_critic_inputs_give_the_observation_built_block_by_block():
    """The recipe's observation (the critic's inputs, then its plan) is built once per state
    from blocks the critic shares; it must equal every block built on its own."""
    checkpoint = load_checkpoint(Path(__file__).resolve().parents[2] / "models" / "critic-plan-0")
    observer = checkpoint.observer
    assert observer._critic_inputs_first
    rng = np.random.default_rng(5)
    lives = rng.uniform(0.0, 1.0, (300, checkpoint.n_cutters))
    lives[lives < 0.08] = 0.0
    lives[:20] = np.maximum(lives[:20], 0.01)  # states where nobody enters
    critic, rule = observer.critic, observer.rule
    entries = 0
    for life in lives:
        known = rule(life)
        by_blocks = build_observation(
            observer.features,
            life,
            wear=observer.wear,
            rule=lambda _state, known=known: known,
            critic=lambda state, known=known: critic.plan_given(state, known),
        )
        shared = checkpoint.observe(life)
        assert shared.dtype == np.float32
        np.testing.assert_array_equal(shared, by_blocks)
        np.testing.assert_array_equal(checkpoint.observe(life, rule_plan=known), by_blocks)
        entries += life.min() <= 0.0
    assert entries > 200


def test_a_critic_with_inputs_of_its_own_builds_them_itself(site):
    """Without ``inputs_are_observation`` the critic's inputs are its own function's: the
    observation does not hand it the blocks it built."""
    from tbmsim.checkpoint.features import Observer

    critic_rule = _critic_rule(site, _critic(site.n_cutters, {}), margin=0.0)
    features = (*INPUTS, "critic_plan")
    assert not Observer(site, features, critic_rule.rule, critic_rule)._critic_inputs_first
    critic_rule.inputs_are_observation = True
    assert Observer(site, features, critic_rule.rule, critic_rule)._critic_inputs_first
