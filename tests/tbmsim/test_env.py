import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import tbmsim
from tbmsim import CutterChangingEnv, Plan, SiteConfig, encode

INFO_KEYS = {
    "jv",
    "ucs",
    "fpi",
    "thrust",
    "penetration",
    "blocky_broken",
    "replaced",
    "moved",
    "bearing_failure",
    "good_cutters",
}


def test_registered_and_made_with_overrides():
    env = gym.make(tbmsim.ENV_ID, cutter_life=40_000)
    assert env.unwrapped.config.cutter_life == 40_000
    env = gym.make(tbmsim.ENV_ID, config=SiteConfig(strokes_per_episode=7))
    assert env.unwrapped.config.strokes_per_episode == 7
    assert env.observation_space.shape == (41,)
    assert env.action_space.shape == (41 * 41,)
    assert env.observation_space.dtype == np.float32


def test_bad_override_is_refused_naming_the_field():
    with pytest.raises(tbmsim.ConfigError, match="cutter_life"):
        CutterChangingEnv(cutter_life="long")


def test_passes_gymnasium_and_sb3_checkers():
    check_env(CutterChangingEnv(strokes_per_episode=50), skip_render_check=True)
    sb3_check_env(CutterChangingEnv(strokes_per_episode=50), warn=True)


def rollout(env, seed, policy=None, steps=None):
    obs, _ = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], []
    rng = np.random.default_rng(seed)
    terminated = False
    while not terminated and (steps is None or len(rewards) < steps):
        action = policy(obs) if policy else rng.uniform(-1, 1, env.action_space.shape)
        obs, r, terminated, truncated, info = env.step(action.astype(np.float32))
        assert not truncated
        observations.append(obs)
        rewards.append(r)
        infos.append(info)
    return np.array(observations), np.array(rewards), infos


def test_same_seed_same_episode_and_different_seed_differs():
    env = CutterChangingEnv(strokes_per_episode=100)
    a = rollout(env, 3)
    b = rollout(env, 3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = rollout(env, 4)
    assert not np.array_equal(a[0], c[0])


def test_episode_ends_after_n_strokes_with_full_info():
    env = CutterChangingEnv(strokes_per_episode=25)
    _, rewards, infos = rollout(env, 0)
    assert len(rewards) == 25
    assert INFO_KEYS <= set(infos[0])
    with pytest.raises(gym.error.ResetNeeded):
        env.step(env.action_space.sample())


def test_wear_recomputed_from_info_penetration():
    config = SiteConfig()
    env = CutterChangingEnv(config=config)
    noop = np.full(41 * 41, -1.0, dtype=np.float32)
    obs, _ = env.reset(seed=11)
    for _ in range(200):
        before = obs.astype(np.float64)
        obs, _, _, _, info = env.step(noop)
        rotations = config.stroke_length / (info["penetration"] / 1000)
        expected = np.maximum(before - rotations * config.rolling_distances / config.cutter_life, 0)
        expected[info["blocky_broken"]] = 0
        np.testing.assert_allclose(obs, expected, atol=1e-6)
        assert info["penetration"] == pytest.approx(
            info["thrust"] / (config.cutterhead_diameter * info["fpi"])
        )


def test_reward_is_on_state_after_action():
    env = CutterChangingEnv()
    env.reset(seed=0)
    env.state[:10] = 0.0  # 31 good: -1 if nothing is done
    _, r, _, _, info = env.step(np.full(41 * 41, -1.0, dtype=np.float32))
    assert r == -1.0 and info["good_cutters"] == 31
    env.reset(seed=0)
    env.state[:10] = 0.0
    _, r, _, _, info = env.step(encode(Plan(replace=tuple(range(10))), 41))
    assert info["good_cutters"] == 41 and info["replaced"] == list(range(10))
    assert -1.0 < r < 1.0


def first_blocky_stroke(env, seed):
    env.reset(seed=seed)
    return next(s for s, b in enumerate(env.geology.blocky_broken) if len(b))


@pytest.mark.parametrize("mode", ["paper", "code"])
def test_bearing_failure_modes(mode):
    # Wear made negligible so that only the blocky event leaves a cutter at 0.
    env = CutterChangingEnv(bearing_check_mode=mode, cutter_life=1e12)
    stroke = first_blocky_stroke(env, 2)
    env.reset(seed=2)
    noop = np.full(41 * 41, -1.0, dtype=np.float32)
    failures = []
    for _ in range(stroke + 2):
        _, r, _, _, info = env.step(noop)
        failures.append((info["bearing_failure"], r))
    if mode == "paper":
        # the cutter broken at the end of `stroke` is still broken at stroke + 1
        assert failures[stroke + 1] == (True, 0.0)
        assert not failures[stroke][0]
    else:
        # the code checks the cutters about to break, which are good when checked
        assert not any(f for f, _ in failures)


def test_step_plan_matches_step_with_encoded_vector():
    a, b = CutterChangingEnv(strokes_per_episode=30), CutterChangingEnv(strokes_per_episode=30)
    a.reset(seed=9)
    b.reset(seed=9)
    plan = Plan.build(replace=[40, 39], moves=[(38, 2)])
    ra = a.step_plan(plan)
    rb = b.step(encode(plan, 41))
    np.testing.assert_array_equal(ra[0], rb[0])
    assert ra[1] == rb[1]


def test_geology_log_replay(tmp_path):
    log = tmp_path / "log.csv"
    log.write_text("penetration\n" + "\n".join(["5.0"] * 10))
    env = CutterChangingEnv(strokes_per_episode=10, geology_log=log)
    _, rewards, infos = rollout(env, 0, policy=lambda o: np.full(1681, -1.0))
    assert [i["penetration"] for i in infos] == [5.0] * 10
    assert rewards.sum() == pytest.approx(10.0)
