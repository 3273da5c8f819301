"""Stable-Baselines3 agents: built from a preset, saved as a checkpoint, rebuilt from one.

This is the one place that constructs SB3 algorithm objects, so training, retraining, research
and the benchmarks build identical agents from one preset, and the checkpoint package
(``tbmsim.checkpoint``) never needs SB3: it only reads the plain tensors saved here.
"""

from __future__ import annotations

import re
import subprocess
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from pydantic import ValidationError
from stable_baselines3.common.base_class import BaseAlgorithm

from tbmsim.candidates import CriticRule
from tbmsim.checkpoint import (
    MANIFEST_FILE,
    TARGET_PREFIXES,
    Checkpoint,
    CheckpointError,
    FeatureObservation,
    Manifest,
    load_checkpoint,
    save_tensors,
    write_manifest,
)
from tbmsim.checkpoint.errors import format_errors
from trainer.presets import Preset, PresetError, build_preset

__all__ = [
    "build_agent",
    "git_commit",
    "library_versions",
    "load_policy_weights",
    "policy_weights",
    "rebuild_sb3_model",
    "save_checkpoint",
]

CRITIC_WEIGHTS_FILE = "critic.pt"


def build_agent(
    preset: Preset,
    env: gym.Env,
    seed: int | None,
    *,
    tensorboard_log: str | None = None,
    **algorithm_overrides: Any,
) -> BaseAlgorithm:
    """A fresh SB3 agent of ``preset`` on ``env`` (CPU, quiet); ``algorithm_overrides`` replace
    the preset's constructor arguments (retrain sets ``learning_starts=0``)."""
    kwargs = preset.algorithm_kwargs(int(np.prod(env.action_space.shape)))
    kwargs.update(algorithm_overrides)
    return preset.algorithm_class()(
        "MlpPolicy",
        env,
        seed=seed,
        device="cpu",
        verbose=0,
        tensorboard_log=tensorboard_log,
        **kwargs,
    )


def library_versions() -> dict[str, str]:
    versions = {}
    for package in ("torch", "numpy", "stable-baselines3", "gymnasium", "pydantic"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            continue
    return versions


def git_commit(repo: Path | None = None) -> str | None:
    try:
        result = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=repo or Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    commit = result.stdout.strip()
    return commit if result.returncode == 0 and re.fullmatch(r"[0-9a-f]{40}", commit) else None


def policy_weights(model: BaseAlgorithm) -> dict[str, torch.Tensor]:
    """The policy's tensors as saved: contiguous CPU copies, target networks left out."""
    return {
        key: value.detach().cpu().clone().contiguous()
        for key, value in model.policy.state_dict().items()
        if not key.startswith(TARGET_PREFIXES)
    }


def save_checkpoint(
    model: BaseAlgorithm,
    folder: str | Path,
    *,
    critic: CriticRule | None = None,
    **fields: Any,
) -> Checkpoint:
    """Save an SB3 model's policy and its manifest into ``folder``; return it reloaded.

    ``fields`` are :class:`~tbmsim.checkpoint.Manifest` fields; ``algorithm``, the shapes,
    ``weights_sha256``, ``library_versions``, ``git_commit`` and ``created_at`` are filled in
    when not given. ``critic``: the rule-with-critic behind the ``critic_plan`` feature; its
    network's weights go to ``critic.pt`` beside the policy's and its parameters to the
    manifest's ``feature_critic``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    weights_file = fields.get("weights_file", "policy.pt")
    weights_sha256 = save_tensors(policy_weights(model), folder / weights_file)
    if critic is not None:
        critic_state = {
            key: value.detach().cpu().clone().contiguous()
            for key, value in critic.critic.state_dict().items()
        }
        fields["feature_critic"] = {
            "weights_file": CRITIC_WEIGHTS_FILE,
            "weights_sha256": save_tensors(critic_state, folder / CRITIC_WEIGHTS_FILE),
            **critic.describe(),
        }
    values: dict[str, Any] = {
        "algorithm": type(model).__name__,
        "observation_shape": [int(s) for s in model.observation_space.shape],
        "action_shape": [int(s) for s in model.action_space.shape],
        "library_versions": library_versions(),
        "git_commit": git_commit(),
        "created_at": datetime.now(UTC),
        **fields,
        "weights_sha256": weights_sha256,
    }
    try:
        manifest = Manifest.model_validate(values)
    except ValidationError as err:
        raise CheckpointError(
            f"{folder / MANIFEST_FILE}: invalid manifest: {format_errors(err)}"
        ) from None
    write_manifest(folder, manifest)
    return load_checkpoint(folder)


def rebuild_sb3_model(
    checkpoint: Checkpoint, env: gym.Env, *, seed: int | None = None, **algorithm_overrides: Any
) -> BaseAlgorithm:
    """The Stable-Baselines3 agent of a checkpoint, to evaluate or to train further.

    Built from the manifest's preset (``trainer.presets.Preset``) and loaded strictly; the
    target networks start as copies of the online ones, which is how SB3 initialises them.
    Optimiser state, the replay buffer and SAC's entropy coefficient are not part of a
    checkpoint and start afresh. An env that observes the bare cutter lives is wrapped in a
    :class:`~tbmsim.checkpoint.FeatureObservation` of the checkpoint's own observer when the
    checkpoint observes more (history-free features only).
    """
    plain = (checkpoint.n_cutters,)
    if env.observation_space.shape == plain and checkpoint.observation_size != plain[0]:
        try:
            env = FeatureObservation(env, checkpoint.observer)
        except ValueError as err:
            raise CheckpointError(f"{checkpoint.model_id}: {err}") from None
    try:
        preset = build_preset(checkpoint.manifest.preset, what="manifest preset")
    except PresetError as err:
        raise CheckpointError(f"{checkpoint.path / MANIFEST_FILE}: {err}") from None
    if preset.algorithm != checkpoint.algorithm:
        raise CheckpointError(
            f"{checkpoint.path / MANIFEST_FILE}: preset algorithm {preset.algorithm} differs from "
            f"algorithm {checkpoint.algorithm}"
        )
    model = build_agent(preset, env, seed, **algorithm_overrides)
    load_policy_weights(model, checkpoint)
    return model


def load_policy_weights(model: BaseAlgorithm, checkpoint: Checkpoint) -> None:
    """The checkpoint's weights into ``model``'s policy, strictly; target networks the
    checkpoint does not store start as copies of the online ones (as SB3 initialises them)."""
    state = dict(checkpoint.weights)
    for key in model.policy.state_dict():
        if key.startswith(TARGET_PREFIXES) and key not in state:
            online = key.replace("_target.", ".", 1)
            if online in state:
                state[key] = state[online].clone()
    try:
        model.policy.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(
            f"{checkpoint.path / checkpoint.manifest.weights_file}: weights do not fit the "
            f"preset's network: {str(err).splitlines()[0]}"
        ) from None
