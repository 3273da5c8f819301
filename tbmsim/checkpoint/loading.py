"""A checkpoint folder loaded for inference: :class:`Checkpoint`, :func:`load_checkpoint` and
:func:`scan_models` (every folder under ``models/``, errors collected per folder)."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError

from tbmsim.actions import Plan, decode, decode_clear_targets
from tbmsim.candidates import CriticRule
from tbmsim.checkpoint.errors import CheckpointError, format_errors
from tbmsim.checkpoint.features import (
    WEAR_FEATURES,
    Observer,
    critic_rule,
    make_feature_rule,
    site_mean_wear,
)
from tbmsim.checkpoint.files import load_tensors, read_manifest, read_planner_evaluation
from tbmsim.checkpoint.manifest import MANIFEST_FILE, Manifest
from tbmsim.checkpoint.networks import PolicyNetworks, build_networks
from tbmsim.checkpoint.summary import PlannerEvaluation
from tbmsim.config import ConfigError, SiteConfig, build_config, site_digest
from tbmsim.policies import make_rule

__all__ = ["CLOSE_CALL", "Checkpoint", "load_checkpoint", "scan_models"]

CLOSE_CALL = 1e-3
"""How near the 0.9 threshold, or a row's best value to its second, the numpy actor's action
must come for :meth:`Checkpoint.predict_plan` to ask torch: a hundred times the largest
difference between the two seen on the shipped models (8e-6)."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the manifest, the site it was trained for and plain torch networks.

    ``q_value`` is the first critic's Q(s, a) for TD3, DDPG and SAC; for PPO and A2C, which
    have no Q function, it is the value net's V(s) and the action is ignored.
    """

    path: Path
    manifest: Manifest
    site_config: SiteConfig
    n_cutters: int
    weights: dict[str, torch.Tensor] = field(repr=False)
    _networks: PolicyNetworks = field(repr=False)
    planner_evaluation: PlannerEvaluation | None = field(default=None, repr=False)
    """The folder's ``planner_evaluation.json`` (None: the planner was not measured with it)."""

    @property
    def algorithm(self) -> str:
        return self.manifest.algorithm

    @property
    def model_id(self) -> str:
        return self.manifest.model_id

    @property
    def observation_size(self) -> int:
        # math.prod, not np.prod: read on every predict, where numpy's costs 10 us.
        return math.prod(self.manifest.observation_shape)

    @property
    def action_size(self) -> int:
        return math.prod(self.manifest.action_shape)

    @property
    def observer(self) -> Observer:
        """The builder of this policy's observation (the manifest's features, rule and
        critic), shared with the training env's wrapper; rebuilt if the manifest's features
        are changed in place."""
        observer = self.__dict__.get("_observer")
        if observer is None or observer.features != tuple(self.manifest.observation_features):
            observer = self.__dict__["_observer"] = Observer(
                self.site_config,
                self.manifest.observation_features,
                rule=self.feature_rule,
                critic=self.feature_critic,
                history=True,
            )
        return observer

    def observe(
        self,
        cutter_life: np.ndarray,
        previous_life_after: np.ndarray | None = None,
        *,
        rule_plan: Plan | None = None,
    ) -> np.ndarray:
        """The observation vector the policy was trained on, from the manifest's features.

        ``previous_life_after`` is the life of each cutter right after the last stroke's plan
        (needed by ``wear_last_stroke``; None at the start of a drive). ``rule_plan``: the
        manifest's ``feature_rule``'s plan for this state when the caller has it already.
        """
        life = np.asarray(cutter_life, dtype=np.float64).reshape(-1)
        if life.shape[0] != self.n_cutters:
            raise ValueError(f"cutter_life: expected {self.n_cutters} values, got {life.shape[0]}")
        before = None
        if previous_life_after is not None and self.observer.uses_history:
            before = np.asarray(previous_life_after, dtype=np.float64).reshape(-1)
            if before.shape != life.shape:
                raise ValueError(
                    f"previous_life_after: expected {self.n_cutters} values, got {before.shape[0]}"
                )
        return self.observer(life, before, rule_plan=rule_plan)

    @functools.cached_property
    def feature_rule(self) -> Any:
        """The rule behind ``rule_plan`` and ``critic_plan`` (None when the policy observes
        neither)."""
        return make_feature_rule(self.manifest.feature_rule, self.site_config)

    @functools.cached_property
    def feature_critic(self) -> CriticRule | None:
        """The rule-with-critic behind ``critic_plan`` (None when the policy does not observe
        it)."""
        return _load_feature_critic(self.path, self.manifest, self.site_config, self.feature_rule)

    @functools.cached_property
    def site_rules(self) -> dict[str, Any] | None:
        """Every rule tuned for the model's site, by kind, built for its site (the manifest's
        ``site_rules``; None when the manifest carries none)."""
        return _site_rules(self.manifest, self.site_config)

    @property
    def baseline_rule(self) -> Any:
        """The best of :attr:`site_rules`: the rule the model is measured against and the
        service's baseline for it (None when the manifest carries no site rules)."""
        rules = self.site_rules
        return None if rules is None else rules[self.manifest.site_rules.best]

    @functools.cached_property
    def site_sha256(self) -> str:
        """SHA-256 of the model's site's canonical JSON (``tbmsim.config.site_digest``)."""
        return site_digest(self.site_config)

    @functools.cached_property
    def mean_wear(self) -> np.ndarray:
        """The site's mean wear per stroke per cutter (``strokes_left``), drawn once per site."""
        return site_mean_wear(self.site_config)

    def _tensor(self, values: np.ndarray, size: int, name: str) -> torch.Tensor:
        array = np.asarray(values, dtype=np.float32).reshape(-1)
        if array.shape[0] != size:
            raise ValueError(f"{name}: expected {size} values, got {array.shape[0]}")
        return torch.as_tensor(array).unsqueeze(0)

    def predict(self, observation: np.ndarray) -> np.ndarray:
        """The deterministic action (flat ``n*n`` float32), as SB3's ``predict(deterministic)``."""
        obs = self._tensor(observation, self.observation_size, "observation")
        with torch.inference_mode():
            action = self._networks.actor_forward(obs)[0].numpy()
        if self._networks.clip_actions:
            return np.clip(action, self._action_low, self._action_high).astype(np.float32)
        # SB3 maps a squashed (tanh) output back to the box [-1, 1] in float32 as
        # low + 0.5 * (a + 1) * (high - low). Both products are exact (by 0.5, then by 2), so
        # that is (a + 1) - 1 rounded as SB3 rounds it, done here in place on the fresh output:
        # the actions stay bit-identical, so no 0.9 threshold or argmax tie decodes differently
        # from SB3's predict.
        np.add(action, 1.0, out=action)
        np.subtract(action, 1.0, out=action)
        return action

    def predict_plan(self, observation: np.ndarray) -> tuple[np.ndarray, Plan]:
        """The action and the plan it decodes to (:func:`tbmsim.actions.decode`, outward moves
        kept), the plan always that of :meth:`predict`'s action.

        The action comes from the numpy actor (:class:`~tbmsim.checkpoint.networks.NumpyActor`,
        :meth:`predict`'s values to float32 rounding, a few 1e-6 at most on the shipped
        models). Where a row of it is a close call, its largest value within
        :data:`CLOSE_CALL` of the 0.9 threshold or of the row's second largest, that rounding
        could decode otherwise: then the action is :meth:`predict`'s own (about 1 state in
        300 of the benchmark's on the default model)."""
        n = self.n_cutters
        numpy_actor = self._networks.numpy_actor
        if numpy_actor is None:
            action = self.predict(observation)
            return action, decode(action, n)
        obs = np.asarray(observation, dtype=np.float32).reshape(-1)
        if obs.shape[0] != self.observation_size:
            raise ValueError(f"observation: expected {self.observation_size} values, got "
                             f"{obs.shape[0]}")
        action = numpy_actor(obs)
        if self._networks.clip_actions:
            action = np.clip(action, self._action_low, self._action_high)
        else:
            np.add(action, 1.0, out=action)  # SB3's rescaling, as in predict
            np.subtract(action, 1.0, out=action)
        targets = decode_clear_targets(action, n, CLOSE_CALL)
        if targets is None:
            action = self.predict(observation)
            return action, decode(action, n)
        return action, Plan.from_targets(targets)

    @functools.cached_property
    def _action_low(self) -> np.ndarray:
        low = np.full(self.action_size, -1.0, dtype=np.float32)
        low.flags.writeable = False
        return low

    @functools.cached_property
    def _action_high(self) -> np.ndarray:
        high = np.full(self.action_size, 1.0, dtype=np.float32)
        high.flags.writeable = False
        return high

    def q_value(self, observation: np.ndarray, action: np.ndarray | None = None) -> float | None:
        """Q(s, a) of the first critic (TD3, DDPG, SAC) or V(s) of the value net (PPO, A2C)."""
        nets = self._networks
        if not self.manifest.critic_trained:
            return None
        obs = self._tensor(observation, self.observation_size, "observation")
        with torch.inference_mode():
            if nets.critic_takes_action:
                if action is None:
                    raise ValueError("action: a Q value needs the action")
                act = self._tensor(action, self.action_size, "action")
                value = nets.critic_forward(torch.cat([obs, act], dim=1))
            else:
                value = nets.critic_forward(obs)
        return float(value.reshape(-1)[0])


    @property
    def advises_by_value(self) -> bool:
        """True when the recipe trained a critic for this actor and chose a value margin: the
        service then compares plans by the critic's values (docs/service.md)."""
        return self.manifest.critic_trained and self.manifest.value_margin is not None

    def plan_values(self, observation: np.ndarray, plans: Sequence[Plan]) -> list[float] | None:
        """The first critic's Q(s, plan) for each plan, in the canonical encoding the recipe
        trained it in (:func:`tbmsim.actions.encode_targets`); None without a trained critic
        or for a critic that scores states only (PPO, A2C). Numpy with the first layer folded
        (:class:`~tbmsim.checkpoint.networks.PlanCritic`): the torch module's values to float32
        rounding."""
        critic = self._networks.plan_critic
        if not self.manifest.critic_trained or critic is None or not plans:
            return None
        n = self.n_cutters
        acting = []
        for plan in plans:
            # Plan.to_targets' order: replacements first, a move of the same cutter over it.
            targets = {i: i for i in plan.replace}
            for move in plan.moves:
                targets[move.source] = move.target
            for cutter, target in targets.items():
                if not (0 <= cutter < n and 0 <= target < n):
                    raise ValueError(f"plan: cutter {cutter} -> {target} is outside 0..{n - 1}")
            acting.append([cutter * n + target for cutter, target in targets.items()])
        return [float(v) for v in critic.values(observation, acting)]


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Load a checkpoint folder; raise :class:`CheckpointError` for anything wrong with it."""
    folder = Path(path)
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: not a checkpoint folder")
    manifest = read_manifest(folder)
    manifest_path = folder / MANIFEST_FILE
    try:
        site = build_config(manifest.site_config)
    except ConfigError as err:
        raise CheckpointError(f"{manifest_path}: site_config: {err}") from None
    n = site.n_cutters
    expected_obs = [n * len(manifest.observation_features)]
    if manifest.observation_shape != expected_obs:
        raise CheckpointError(
            f"{manifest_path}: observation_shape {manifest.observation_shape} does not fit "
            f"{n} cutters x {len(manifest.observation_features)} features (expected {expected_obs})"
        )
    if manifest.action_shape != [n * n]:
        raise CheckpointError(
            f"{manifest_path}: action_shape {manifest.action_shape} does not fit {n} cutters "
            f"(the paper's flat encoding needs [{n * n}])"
        )
    weights_path = folder / manifest.weights_file
    weights = load_tensors(weights_path, manifest.weights_sha256)
    weights = {
        k: v.detach().to(torch.float32) if v.is_floating_point() else v for k, v in weights.items()
    }
    try:
        networks = build_networks(
            manifest.algorithm,
            manifest.activation,
            manifest.net_arch,
            manifest.critic_arch or manifest.net_arch,
            int(np.prod(manifest.observation_shape)),
            int(np.prod(manifest.action_shape)),
            weights,
        )
    except (KeyError, ValueError, RuntimeError) as err:
        message = err.args[0] if err.args else str(err)
        raise CheckpointError(
            f"{weights_path}: weights do not match the manifest: {message}"
        ) from None
    if WEAR_FEATURES.intersection(manifest.observation_features):
        site_mean_wear(site)  # drawn now, so no request pays for the geologies
    try:
        rule = make_feature_rule(manifest.feature_rule, site)
    except ValueError as err:
        raise CheckpointError(f"{manifest_path}: feature_rule: {err}") from None
    planner_evaluation = read_planner_evaluation(folder)
    checkpoint = Checkpoint(folder, manifest, site, n, weights, networks, planner_evaluation)
    # Built once here, where errors are reported, not on a request's first use.
    checkpoint.__dict__["feature_rule"] = rule
    checkpoint.__dict__["feature_critic"] = _load_feature_critic(folder, manifest, site, rule)
    try:
        checkpoint.__dict__["site_rules"] = _site_rules(manifest, site)
    except ValueError as err:
        raise CheckpointError(f"{manifest_path}: site_rules: {err}") from None
    checkpoint.observer  # noqa: B018 - built now, for the same reason
    checkpoint.site_sha256  # noqa: B018 - the planner's measurement is matched by it
    return checkpoint


def _site_rules(manifest: Manifest, site: SiteConfig) -> dict[str, Any] | None:
    tuned = manifest.site_rules
    if tuned is None:
        return None
    rules = {}
    for kind in tuned.rules:
        spec = tuned.spec(kind)
        try:
            rules[kind] = make_rule(spec.kind, site, **spec.params)
        except ValidationError as err:
            raise ValueError(f"rules.{kind}: {format_errors(err)}") from None
    return rules


def _load_feature_critic(
    folder: Path, manifest: Manifest, site: SiteConfig, rule: Any
) -> CriticRule | None:
    critic = manifest.feature_critic
    if critic is None:
        return None
    path = folder / critic.weights_file
    weights = load_tensors(path, critic.weights_sha256)
    weights = {k: v.detach().to(torch.float32) for k, v in weights.items()}
    try:
        return critic_rule(critic, weights, rule, site)
    except ValueError as err:
        raise CheckpointError(
            f"{path}: critic weights do not match the manifest's feature_critic: {err}"
        ) from None


def scan_models(models_dir: str | Path) -> tuple[dict[str, Checkpoint], dict[str, str]]:
    """Load every ``*/manifest.json`` folder; errors are collected per folder name, never raised."""
    loaded: dict[str, Checkpoint] = {}
    errors: dict[str, str] = {}
    root = Path(models_dir)
    if not root.is_dir():
        return loaded, errors
    for manifest_path in sorted(root.glob(f"*/{MANIFEST_FILE}")):
        folder = manifest_path.parent
        try:
            checkpoint = load_checkpoint(folder)
        except CheckpointError as err:
            errors[folder.name] = str(err)
            continue
        if checkpoint.model_id in loaded:
            errors[folder.name] = (
                f"{manifest_path}: model_id {checkpoint.model_id!r} is already used by "
                f"{loaded[checkpoint.model_id].path}"
            )
            continue
        loaded[checkpoint.model_id] = checkpoint
    return loaded, errors
