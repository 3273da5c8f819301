"""The plain forward passes of a checkpoint (``tbmsim.checkpoint.networks``): the numpy actor
equals the torch actor to float32 rounding and its plans are always ``predict``'s (torch decides
the close calls); Q of whole plans in numpy with the critic's first layer folded around the
plans' encoding equals the torch critic on the encoded plans to float32 rounding; the actor's
rescaling done in place is SB3's arithmetic bit for bit (``tests/app/test_service_values.py``:
the advisor decides as with the torch critic)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tbmsim.actions import Plan, decode, encode_targets
from tbmsim.checkpoint import load_checkpoint
from tbmsim.checkpoint.loading import CLOSE_CALL, Checkpoint
from tbmsim.checkpoint.networks import NumpyActor, build_networks

torch.set_num_threads(1)

MODELS = Path(__file__).resolve().parents[2] / "models"
N = 5


def _weights(seed: int, obs: int, act: int, hidden: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)

    def layer(out_size: int, in_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.randn(out_size, in_size, generator=generator) / in_size**0.5,
            torch.randn(out_size, generator=generator) * 0.1,
        )

    weights: dict[str, torch.Tensor] = {}
    for prefix, sizes in (
        ("actor.mu", [(hidden, obs), (hidden, hidden), (act, hidden)]),
        ("critic.qf0", [(hidden, obs + act), (hidden, hidden), (1, hidden)]),
    ):
        for k, (out_size, in_size) in enumerate(sizes):
            weight, bias = layer(out_size, in_size)
            weights[f"{prefix}.{2 * k}.weight"] = weight
            weights[f"{prefix}.{2 * k}.bias"] = bias
    return weights


def _plans(rng: np.random.Generator) -> list[Plan]:
    plans = [Plan(), Plan.build(list(range(N))), Plan.build([], [(N - 1, 0)])]
    for _ in range(12):
        cutters = rng.permutation(N)
        replace = sorted(cutters[: rng.integers(0, N)].tolist())
        rest = [c for c in cutters.tolist() if c not in replace and c > 0]
        moves = [(c, int(rng.integers(0, c))) for c in rest[: rng.integers(0, 2)]]
        plans.append(Plan.build(replace, moves))
    return plans


def _torch_values(networks, observation: np.ndarray, plans: list[Plan]) -> np.ndarray:
    targets = np.stack([plan.to_targets(N) for plan in plans])
    actions = torch.as_tensor(encode_targets(targets))
    obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)).unsqueeze(0)
    with torch.inference_mode():
        values = networks.critic_forward(torch.cat([obs.expand(len(plans), -1), actions], 1))
    return values.reshape(-1).numpy()


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_plan_critic_equals_the_torch_critic_on_encoded_plans(activation):
    obs_size, hidden = 2 * N, 16
    networks = build_networks(
        "TD3", activation, [hidden, hidden], [hidden, hidden], obs_size, N * N,
        _weights(3, obs_size, N * N, hidden),
    )
    assert networks.plan_critic is not None
    rng = np.random.default_rng(0)
    for _ in range(20):
        observation = rng.random(obs_size).astype(np.float32)
        plans = _plans(rng)
        acting = [
            [cutter * N + int(t) for cutter, t in enumerate(plan.to_targets(N)) if t >= 0]
            for plan in plans
        ]
        ours = networks.plan_critic.values(observation, acting)
        assert ours.dtype == np.float32 and ours.shape == (len(plans),)
        np.testing.assert_allclose(
            ours, _torch_values(networks, observation, plans), rtol=1e-5, atol=1e-5
        )


def test_a_critic_of_states_has_no_plan_critic():
    obs_size, hidden = N, 8
    generator = torch.Generator().manual_seed(0)
    weights = {}
    for prefix, sizes in (
        ("mlp_extractor.policy_net", [(hidden, obs_size)]),
        ("action_net", [(N * N, hidden)]),
        ("mlp_extractor.value_net", [(hidden, obs_size)]),
        ("value_net", [(1, hidden)]),
    ):
        for k, (out_size, in_size) in enumerate(sizes):
            stem = f"{prefix}.{2 * k}" if prefix.startswith("mlp") else prefix
            weights[f"{stem}.weight"] = torch.randn(out_size, in_size, generator=generator)
            weights[f"{stem}.bias"] = torch.randn(out_size, generator=generator)
    networks = build_networks("PPO", "tanh", [hidden], [hidden], obs_size, N * N, weights)
    assert networks.plan_critic is None


@pytest.fixture(scope="module")
def default_model() -> Checkpoint:
    model_id = (MODELS / "DEFAULT").read_text(encoding="utf-8").strip()
    return load_checkpoint(MODELS / model_id)


def _states(n_cutters: int, count: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lives = rng.random((count, n_cutters))
    lives[lives < 0.05] = 0.0  # entry states, where the critic is asked
    return list(lives)


def test_the_defaults_plan_values_equal_its_torch_critic(default_model):
    n = default_model.n_cutters
    rng = np.random.default_rng(1)
    for life in _states(n, 30, seed=2):
        observation = default_model.observe(life)
        plans = [
            Plan(),
            Plan.build(np.flatnonzero(life < 0.5).tolist()),
            Plan.build([0], [(n - 1, int(rng.integers(1, n - 1)))]),
        ]
        targets = np.stack([plan.to_targets(n) for plan in plans])
        actions = torch.as_tensor(encode_targets(targets))
        obs = torch.as_tensor(observation).unsqueeze(0)
        with torch.inference_mode():
            expected = default_model._networks.critic_forward(
                torch.cat([obs.expand(len(plans), -1), actions], 1)
            )
        np.testing.assert_allclose(
            default_model.plan_values(observation, plans),
            expected.reshape(-1).numpy(),
            rtol=1e-5,
            atol=1e-5,
        )


def test_the_defaults_predict_is_sb3s_rescaling_bit_for_bit(default_model):
    for life in _states(default_model.n_cutters, 30, seed=3):
        observation = default_model.observe(life)
        obs = torch.as_tensor(observation).unsqueeze(0)
        with torch.inference_mode():
            squashed = default_model._networks.actor_forward(obs)[0].numpy().copy()
        low = np.full_like(squashed, -1.0)
        high = np.full_like(squashed, 1.0)
        # Stable-Baselines3's unscale_action, in the action space's float32.
        expected = low + (0.5 * (squashed + 1.0) * (high - low))
        action = default_model.predict(observation)
        assert action.dtype == np.float32
        np.testing.assert_array_equal(action, expected)


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_numpy_actor_equals_the_torch_actor(activation):
    obs_size, hidden = 2 * N, 16
    networks = build_networks(
        "TD3", activation, [hidden, hidden], [hidden, hidden], obs_size, N * N,
        _weights(5, obs_size, N * N, hidden),
    )
    assert isinstance(networks.numpy_actor, NumpyActor)
    rng = np.random.default_rng(3)
    for _ in range(50):
        observation = rng.random(obs_size).astype(np.float32)
        with torch.inference_mode():
            expected = networks.actor_forward(torch.as_tensor(observation).unsqueeze(0))[0]
        ours = networks.numpy_actor(observation)
        assert ours.dtype == np.float32
        np.testing.assert_allclose(ours, expected.numpy(), rtol=0, atol=1e-6)


def test_the_defaults_numpy_plans_are_predicts(default_model):
    n = default_model.n_cutters
    states = _states(n, 400, seed=5) + [np.ones(n), np.zeros(n)]
    for life in states:
        observation = default_model.observe(life)
        action, plan = default_model.predict_plan(observation)
        expected = default_model.predict(observation)
        assert plan == decode(expected, n)
        np.testing.assert_allclose(action, expected, rtol=0, atol=1e-5)


def test_a_close_call_is_decided_by_torch(default_model, monkeypatch):
    n = default_model.n_cutters
    observation = default_model.observe(_states(n, 1, seed=6)[0])
    exact = default_model.predict(observation)
    numpy_actor = default_model._networks.numpy_actor

    def near(value: float):
        def forward(obs):
            out = numpy_actor(obs)
            out[3 * n + 7] = value  # row 3's best, where the rounding could decide
            return out

        return forward

    for value in (0.9 + CLOSE_CALL / 2, 0.9 - CLOSE_CALL / 2):
        monkeypatch.setattr(default_model._networks, "numpy_actor", near(value))
        action, plan = default_model.predict_plan(observation)
        np.testing.assert_array_equal(action, exact)  # torch's own action
        assert plan == decode(exact, n)
    # Far from every decision the numpy action stands.
    monkeypatch.setattr(default_model._networks, "numpy_actor", near(0.999))
    action, _ = default_model.predict_plan(observation)
    assert action[3 * n + 7] == pytest.approx(0.999, abs=1e-6)
    assert not np.array_equal(action, exact)


def test_plan_critic_refuses_an_encoding_index_outside_the_action():
    obs_size, hidden = 2 * N, 8
    networks = build_networks(
        "TD3", "relu", [hidden, hidden], [hidden, hidden], obs_size, N * N,
        _weights(1, obs_size, N * N, hidden),
    )
    observation = np.zeros(obs_size, dtype=np.float32)
    for bad in (-1, N * N):
        with pytest.raises(ValueError, match="encoding index"):
            networks.plan_critic.values(observation, [[0], [bad]])
    # No plan acts: the constant of the folded first layer alone.
    assert networks.plan_critic.values(observation, [[]]).shape == (1,)
