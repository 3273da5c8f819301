"""The checkpoint format: round trip per algorithm, inference equal to SB3's, hostile files."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tbmsim.checkpoint import (
    CheckpointError,
    load_checkpoint,
    scan_models,
)
from tbmsim.env import CutterChangingEnv
from trainer.agents import rebuild_sb3_model, save_checkpoint
from trainer.presets import build_preset

ALGORITHMS = ["TD3", "DDPG", "SAC", "PPO", "A2C"]


def _tiny_preset(algorithm: str):
    extra = (
        {"learning_starts": 50, "batch_size": 32}
        if algorithm in ("TD3", "DDPG", "SAC")
        else {"n_steps": 40}
    )
    if algorithm == "PPO":
        extra["batch_size"] = 20
    return build_preset({"algorithm": algorithm, "net_arch": [16], "activation": "tanh", **extra})


def _train(algorithm: str, site, folder: Path):
    preset = _tiny_preset(algorithm)
    env = CutterChangingEnv(config=site)
    model = preset.algorithm_class()(
        "MlpPolicy", env, seed=3, device="cpu", **preset.algorithm_kwargs(site.n_cutters**2)
    )
    model.learn(200)
    checkpoint = save_checkpoint(
        model,
        folder,
        model_id=f"tiny-{algorithm.lower()}",
        net_arch=[16],
        critic_arch=None,
        activation="tanh",
        site_config=site.model_dump(),
        preset=preset.model_dump(),
        preset_name="tiny",
        seeds=[3],
        timesteps=200,
    )
    return model, checkpoint


@pytest.fixture(scope="module")
def trained(tmp_path_factory, small_site):
    root = tmp_path_factory.mktemp("models")
    return root, {a: _train(a, small_site, root / f"tiny-{a.lower()}") for a in ALGORITHMS}


def _observations(n: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    life = rng.random((30, n)).astype(np.float32)
    life[:5] = 0.0  # broken cutters are common inputs
    life[5:10] = 1.0
    return life


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_round_trip_predicts_like_sb3(trained, algorithm, small_site):
    root, models = trained
    model, _ = models[algorithm]
    checkpoint = load_checkpoint(root / f"tiny-{algorithm.lower()}")
    assert checkpoint.algorithm == algorithm
    assert checkpoint.n_cutters == small_site.n_cutters == 5
    assert checkpoint.site_config == small_site
    for obs in _observations(5):
        ours = checkpoint.predict(checkpoint.observe(obs))
        theirs, _ = model.predict(obs, deterministic=True)
        assert ours.shape == (25,) and ours.dtype == np.float32
        np.testing.assert_array_equal(ours, theirs)  # bit-identical: same decoded plan


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_the_numpy_actors_plan_is_sb3s(trained, algorithm, small_site):
    """The service's path (predict_plan: the numpy actor, torch at a close call) decodes every
    state to the plan of SB3's own action; its action is SB3's to float32 rounding."""
    from tbmsim.actions import decode

    root, models = trained
    model, _ = models[algorithm]
    checkpoint = load_checkpoint(root / f"tiny-{algorithm.lower()}")
    for obs in _observations(5):
        observation = checkpoint.observe(obs)
        action, plan = checkpoint.predict_plan(observation)
        theirs, _ = model.predict(obs, deterministic=True)
        assert plan == decode(theirs, 5)
        assert action.dtype == np.float32
        np.testing.assert_allclose(action, theirs, rtol=0, atol=1e-5)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_q_value_is_first_critic_or_value_net(trained, algorithm):
    root, models = trained
    model, checkpoint = models[algorithm]
    obs = _observations(5)[12]
    action = checkpoint.predict(obs)
    obs_t = torch.as_tensor(obs).unsqueeze(0)
    with torch.no_grad():
        if algorithm in ("PPO", "A2C"):
            expected = float(model.policy.predict_values(obs_t)[0, 0])
        else:
            expected = float(model.critic(obs_t, torch.as_tensor(action).unsqueeze(0))[0][0, 0])
    assert checkpoint.q_value(obs, action) == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("algorithm", ["TD3", "SAC", "PPO"])
def test_rebuild_sb3_model_loads_the_same_policy(trained, algorithm, small_site):
    root, models = trained
    model, checkpoint = models[algorithm]
    rebuilt = rebuild_sb3_model(checkpoint, CutterChangingEnv(config=small_site), seed=0)
    for obs in _observations(5)[:10]:
        np.testing.assert_array_equal(
            rebuilt.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
        )
    if algorithm == "TD3":
        for online, target in zip(
            rebuilt.actor.parameters(), rebuilt.actor_target.parameters(), strict=True
        ):
            assert torch.equal(online, target)


def test_weights_hold_no_target_networks(trained):
    root, _ = trained
    weights = torch.load(root / "tiny-td3" / "policy.pt", weights_only=True)
    assert weights and not any(k.startswith(("actor_target", "critic_target")) for k in weights)


def test_observe_builds_wear_feature(trained):
    _, models = trained
    checkpoint = models["TD3"][1]
    checkpoint.manifest.observation_features = ["cutter_life", "wear_last_stroke"]
    try:
        life = np.array([0.5, 0.4, 0.3, 0.2, 0.0])
        before = np.array([0.6, 0.4, 0.5, 0.2, 0.1])
        obs = checkpoint.observe(life, before)
        np.testing.assert_allclose(obs, np.r_[life, [0.1, 0.0, 0.2, 0.0, 0.1]], atol=1e-7)
        np.testing.assert_array_equal(checkpoint.observe(life)[5:], np.zeros(5))
    finally:
        checkpoint.manifest.observation_features = ["cutter_life"]
    with pytest.raises(ValueError, match="cutter_life: expected 5 values"):
        checkpoint.observe(np.ones(4))


# --- hostile and broken folders -------------------------------------------------------------


@pytest.fixture
def copy_of(trained, tmp_path):
    root, _ = trained

    def make(algorithm: str = "TD3") -> Path:
        target = tmp_path / f"copy-{algorithm.lower()}"
        shutil.copytree(root / f"tiny-{algorithm.lower()}", target)
        return target

    return make


def _rewrite_weights(folder: Path, payload: bytes) -> None:
    (folder / "policy.pt").write_bytes(payload)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["weights_sha256"] = hashlib.sha256(payload).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


class _Payload:
    marker: str = ""

    def __reduce__(self):
        import os

        return (os.mkdir, (self.marker,))


def test_pickle_payload_is_refused_and_never_runs(copy_of, tmp_path):
    folder = copy_of()
    marker = tmp_path / "payload-ran"
    payload = _Payload()
    payload.marker = str(marker)
    _rewrite_weights(folder, pickle.dumps({"actor.mu.0.weight": payload}))
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(folder)
    assert not marker.exists()


def test_torch_file_with_payload_is_refused(copy_of, tmp_path):
    folder = copy_of()
    marker = tmp_path / "payload-ran-too"
    payload = _Payload()
    payload.marker = str(marker)
    torch.save({"actor.mu.0.weight": payload}, folder / "evil.pt")
    _rewrite_weights(folder, (folder / "evil.pt").read_bytes())
    with pytest.raises(CheckpointError, match="policy.pt"):
        load_checkpoint(folder)
    assert not marker.exists()


def test_truncated_weights_are_refused(copy_of):
    folder = copy_of()
    data = (folder / "policy.pt").read_bytes()
    _rewrite_weights(folder, data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a plain tensor file"):
        load_checkpoint(folder)


def test_changed_weights_fail_the_checksum(copy_of):
    folder = copy_of()
    data = bytearray((folder / "policy.pt").read_bytes())
    data[-100] ^= 0xFF
    (folder / "policy.pt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256 .* does not match"):
        load_checkpoint(folder)


def test_wrong_tensor_shapes_are_refused(copy_of):
    folder = copy_of()
    weights = torch.load(folder / "policy.pt", weights_only=True)
    weights["actor.mu.0.weight"] = torch.zeros(16, 7)
    torch.save(weights, folder / "policy.pt")
    _rewrite_weights(folder, (folder / "policy.pt").read_bytes())
    with pytest.raises(CheckpointError, match="actor input size 7"):
        load_checkpoint(folder)


def test_missing_layer_is_refused(copy_of):
    folder = copy_of("PPO")
    weights = torch.load(folder / "policy.pt", weights_only=True)
    del weights["value_net.weight"]
    torch.save(weights, folder / "policy.pt")
    _rewrite_weights(folder, (folder / "policy.pt").read_bytes())
    with pytest.raises(CheckpointError, match="value_net"):
        load_checkpoint(folder)


def test_site_with_other_cutter_count_is_refused(copy_of):
    folder = copy_of()
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["site_config"]["cutterhead_diameter"] = 8.0
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="does not fit 41 cutters"):
        load_checkpoint(folder)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.update(unexpected=1), "unexpected: Extra inputs are not permitted"),
        (lambda m: m.update(model_id="../etc"), "model_id: String should match pattern"),
        (lambda m: m.update(algorithm="DQN"), "algorithm: Input should be"),
        (lambda m: m.update(observation_features=["ucs"]), "unknown observation feature 'ucs'"),
        (lambda m: m.pop("weights_sha256"), "weights_sha256: Field required"),
        (lambda m: m["site_config"].update(alpha=0.9), "alpha \\+ beta \\+ gamma \\+ delta"),
    ],
)
def test_bad_manifest_fields_are_named(copy_of, edit, message):
    folder = copy_of()
    manifest = json.loads((folder / "manifest.json").read_text())
    edit(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(folder)


def test_missing_files_and_bad_json(copy_of, tmp_path):
    with pytest.raises(CheckpointError, match="not a checkpoint folder"):
        load_checkpoint(tmp_path / "nowhere")
    folder = copy_of()
    (folder / "policy.pt").unlink()
    with pytest.raises(CheckpointError, match="policy.pt: no such file"):
        load_checkpoint(folder)
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="manifest.json: not valid JSON"):
        load_checkpoint(folder)
    (folder / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="manifest.json: no such file"):
        load_checkpoint(folder)


def test_scan_models_collects_errors_per_folder(trained, tmp_path):
    root, _ = trained
    models_dir = tmp_path / "models"
    shutil.copytree(root / "tiny-td3", models_dir / "good")
    shutil.copytree(root / "tiny-td3", models_dir / "duplicate")
    (models_dir / "broken").mkdir()
    (models_dir / "broken" / "manifest.json").write_text("[]")
    (models_dir / "no-manifest").mkdir()
    loaded, errors = scan_models(models_dir)
    assert list(loaded) == ["tiny-td3"]
    # Folders load in name order, so the second folder with the same model id is the error.
    assert set(errors) == {"broken", "good"}
    assert "already used" in errors["good"]
    assert "invalid manifest" in errors["broken"]
    assert scan_models(tmp_path / "absent") == ({}, {})


def test_untrained_critic_gives_no_q_value(trained, tmp_path):
    import json
    import shutil

    root, models = trained
    _, checkpoint = models["TD3"]
    copy = tmp_path / "actor-only"
    shutil.copytree(checkpoint.path, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["critic_trained"] = False
    (copy / "manifest.json").write_text(json.dumps(manifest))
    actor_only = load_checkpoint(copy)
    obs = _observations(5)[3]
    assert checkpoint.q_value(obs, checkpoint.predict(obs)) is not None
    assert actor_only.q_value(obs, actor_only.predict(obs)) is None
    np.testing.assert_array_equal(actor_only.predict(obs), checkpoint.predict(obs))
