"""What a policy observes: the feature blocks, the rule and critic behind two of them, and the
one :class:`Observer` that builds an observation from cutter lives, for the service's requests
(``Checkpoint.observe``), for training (:class:`FeatureObservation` around the env) and for
research alike.

Every block is ``n_cutters`` values long and is built from the cutter lives and the site alone
(``wear_last_stroke`` also from the life after the last plan), so the service rebuilds it from a
request; no geology is drawn per request.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tbmsim.actions import Plan
from tbmsim.candidates import CandidateCritic, CriticRule, family_names
from tbmsim.checkpoint.errors import format_errors
from tbmsim.config import SiteConfig
from tbmsim.policies import make_rule, mean_wear_per_stroke

__all__ = [
    "DEFAULT_FEATURES",
    "FeatureCritic",
    "FeatureObservation",
    "FeatureRule",
    "HISTORY_FREE_FEATURES",
    "OBSERVATION_FEATURES",
    "Observer",
    "RuleSpec",
    "STROKES_LEFT_SCALE",
    "build_observation",
    "critic_rule",
    "make_feature_rule",
    "site_mean_wear",
]

# ``strokes_left`` is divided by this many strokes (and clipped to 1): the urgency rule's
# horizon (about 50 strokes) then sits near 0.25, and every cutter's scale is the same.
STROKES_LEFT_SCALE = 200.0
OBSERVATION_FEATURES: dict[str, str] = {
    "cutter_life": "life of each cutter, 1 new, 0 broken or worn out",
    "wear_last_stroke": "life lost by each cutter in the last stroke (life after the last plan "
    "minus life now, floored at 0; 0 before the first stroke)",
    "cutter_broken": "1 where a cutter's life is 0 or below (broken or worn out), else 0",
    "strokes_left": "strokes each cutter lasts at its mean wear per stroke on the manifest's "
    "site (life / tbmsim.policies.mean_wear_per_stroke, 50 training geologies), divided by "
    f"{STROKES_LEFT_SCALE:g} strokes and clipped to [0, 1] (1: {STROKES_LEFT_SCALE:g} strokes "
    "or more)",
    "rule_plan": "1 where the manifest's feature_rule (a tbmsim.policies rule, its kind and "
    "parameters, for the manifest's site) acts on the cutter on this state (replaces it or moves "
    "it away), else 0: the policy learns where to differ from that rule",
    "critic_plan": "1 where the manifest's feature_critic (feature_rule with each entry's plan "
    "chosen among candidate plans by a small learned critic, tbmsim.candidates.CriticRule; "
    "its weights in the checkpoint folder) acts on the cutter on this state, else 0",
}
# The published clones observe the cutter lives only.
DEFAULT_FEATURES: tuple[str, ...] = ("cutter_life",)
# What an env wrapper (training) can build: everything but the last stroke's wear, which needs
# the life after the plan really carried out, known to the service but not to a wrapper.
HISTORY_FREE_FEATURES: tuple[str, ...] = tuple(
    f for f in OBSERVATION_FEATURES if f != "wear_last_stroke"
)
# The features that need the site's mean wear per stroke (critic_plan: for its candidates).
WEAR_FEATURES = frozenset({"strokes_left", "critic_plan"})
# The features built from the manifest's feature_rule.
RULE_FEATURES = frozenset({"rule_plan", "critic_plan"})
FILE_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"


class RuleSpec(BaseModel):
    """A rule-based policy named by its kind and parameters (``tbmsim.policies.make_rule``),
    which rebuilds it for a site."""

    model_config = ConfigDict(extra="forbid")

    kind: str = Field(min_length=1, max_length=64)
    # None is a value some rules take (the threshold rule's x=None: never enter on life).
    params: dict[str, float | int | bool | None] = Field(default_factory=dict)

    @classmethod
    def of(cls, rule: Any) -> RuleSpec:
        """The spec of a ``tbmsim.policies`` rule (its site facts, e.g. mean wear, left out:
        they are rebuilt from the site)."""
        return cls(kind=rule.kind, params=rule.params())


# The rule behind the rule_plan and critic_plan features, as a manifest names it.
FeatureRule = RuleSpec


class FeatureCritic(BaseModel):
    """The candidate critic behind the ``critic_plan`` feature (``tbmsim.candidates``): its
    weights file in the checkpoint folder and what it was trained on. Its base rule is the
    manifest's ``feature_rule``."""

    model_config = ConfigDict(extra="forbid")

    weights_file: str = Field(pattern=FILE_PATTERN, max_length=128)
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    input_features: list[str] = Field(
        min_length=1, description="The observation blocks the critic reads (history-free)."
    )
    families: list[str] = Field(
        min_length=1, description="Candidate families, one critic output each, in order."
    )
    hidden: int = Field(ge=1, le=4096, description="Width of the critic's two hidden layers.")
    margin: float = Field(
        ge=0.0, allow_inf_nan=False, description="Predicted gain a candidate needs to win."
    )
    horizons: list[float] = Field(default_factory=list)
    span_horizons: list[float] = Field(default_factory=list)
    life_levels: list[float] = Field(default_factory=list)

    @field_validator("input_features")
    @classmethod
    def _history_free_inputs(cls, features: list[str]) -> list[str]:
        allowed = [f for f in HISTORY_FREE_FEATURES if f != "critic_plan"]
        for name in features:
            if name not in allowed:
                raise ValueError(f"{name!r} cannot feed the critic; allowed: {', '.join(allowed)}")
        if len(set(features)) != len(features):
            raise ValueError("an input feature is listed twice")
        return features

    @field_validator("horizons", "span_horizons", "life_levels")
    @classmethod
    def _finite_levels(cls, values: list[float]) -> list[float]:
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError("each value must be a finite number above 0")
        return values

    @model_validator(mode="after")
    def _families_of_candidates(self) -> FeatureCritic:
        expected = family_names(self.horizons, self.span_horizons, self.life_levels)
        if self.families != expected:
            raise ValueError(
                f"families {self.families} do not match the candidates of these horizons and "
                f"levels {expected}"
            )
        return self


def site_mean_wear(config: SiteConfig) -> np.ndarray:
    """The site's mean life lost per stroke per cutter (``tbmsim.policies.mean_wear_per_stroke``,
    50 geologies of training seeds), computed once per site; read-only."""
    # Keyed by the config's JSON: SiteConfig objects cannot be cache keys, because comparing
    # two equal ones compares their cached numpy properties too, which raises.
    return _mean_wear_of(config.model_dump_json())


@functools.lru_cache(maxsize=32)
def _mean_wear_of(config_json: str) -> np.ndarray:
    config = SiteConfig.model_validate_json(config_json)
    wear = np.asarray(mean_wear_per_stroke(config), dtype=np.float64).reshape(-1)
    wear.flags.writeable = False
    return wear


def build_observation(
    features: Sequence[str],
    cutter_life: np.ndarray,
    *,
    wear: np.ndarray | None = None,
    previous_life_after: np.ndarray | None = None,
    rule: Callable[[np.ndarray], Any] | None = None,
    critic: Callable[[np.ndarray], Any] | None = None,
) -> np.ndarray:
    """The observation of ``features`` (see :data:`OBSERVATION_FEATURES`), float32.

    ``cutter_life`` is one state ``(n,)`` or a batch ``(B, n)``; the feature blocks are
    concatenated along the last axis. ``wear`` (the site's :func:`site_mean_wear`) is needed by
    ``strokes_left``; ``previous_life_after`` (same shape as ``cutter_life``, None at the start
    of a drive) by ``wear_last_stroke``; ``rule`` (a history-free ``life -> Plan``, the
    manifest's :func:`make_feature_rule`) by ``rule_plan``; ``critic`` (the manifest's
    :class:`~tbmsim.candidates.CriticRule`) by ``critic_plan``. No geology is drawn here: this
    runs per request.
    """
    life = np.asarray(cutter_life, dtype=np.float64)
    blocks = []
    for feature in features:
        if feature == "cutter_life":
            blocks.append(life)
        elif feature == "wear_last_stroke":
            if previous_life_after is None:
                blocks.append(np.zeros_like(life))
            else:
                before = np.asarray(previous_life_after, dtype=np.float64)
                if before.shape != life.shape:
                    raise ValueError(
                        f"previous_life_after: expected {life.shape[-1]} values, "
                        f"got {before.shape[-1] if before.ndim else 1}"
                    )
                blocks.append(np.clip(before - life, 0.0, None))
        elif feature == "cutter_broken":
            blocks.append((life <= 0).astype(np.float64))
        elif feature == "strokes_left":
            if wear is None:
                raise ValueError("strokes_left needs the site's mean wear per stroke")
            per_stroke = np.asarray(wear, dtype=np.float64)
            if per_stroke.shape != life.shape[-1:]:
                raise ValueError(
                    f"wear: expected {life.shape[-1]} values, got {per_stroke.shape[-1]}"
                )
            if per_stroke.min() > 0:
                left = life / per_stroke  # the same division, without the guard's cost
            else:
                with np.errstate(divide="ignore", invalid="ignore"):
                    left = np.where(per_stroke > 0, life / per_stroke, np.inf)
            blocks.append(np.minimum(np.maximum(left / STROKES_LEFT_SCALE, 0.0), 1.0))
        elif feature == "rule_plan":
            if rule is None:
                raise ValueError("rule_plan needs the rule it is built from")
            blocks.append(_rule_acts(rule, life))
        elif feature == "critic_plan":
            if critic is None:
                raise ValueError("critic_plan needs the critic it is built from")
            blocks.append(_rule_acts(critic, life))
        else:
            raise ValueError(f"unknown observation feature {feature!r}")
    return np.concatenate(blocks, axis=-1).astype(np.float32)


def _rule_acts(rule: Callable[[np.ndarray], Any], life: np.ndarray) -> np.ndarray:
    """1 where ``rule``'s plan for each state acts on the cutter, for one state or a batch."""
    if life.ndim == 1:
        acts = np.zeros(life.shape[0])
        acted = rule(life).acted_on
        if acted:
            acts[list(acted)] = 1.0
        return acts
    states = life.reshape(-1, life.shape[-1])
    acts = np.zeros(states.shape)
    for row, state in zip(acts, states, strict=True):
        acted = rule(state).acted_on
        if acted:
            row[list(acted)] = 1.0
    return acts.reshape(life.shape)


def make_feature_rule(spec: RuleSpec | None, site: SiteConfig) -> Any:
    """The rule of a manifest's ``feature_rule`` for its site (None without one); a kind or
    parameter the rules do not know, or a rule that needs the last stroke, is a ValueError."""
    if spec is None:
        return None
    try:
        rule = make_rule(spec.kind, site, **spec.params)
    except ValidationError as err:
        raise ValueError(format_errors(err)) from None
    if rule.uses_history:
        raise ValueError(
            f"rule {rule.name} reads the last stroke; rule_plan and critic_plan need one that "
            "does not"
        )
    return rule


def critic_rule(
    critic: FeatureCritic,
    weights: dict[str, torch.Tensor],
    rule: Callable[[np.ndarray], Any],
    site: SiteConfig,
) -> CriticRule:
    """The :class:`~tbmsim.candidates.CriticRule` of a manifest's ``feature_critic`` over its
    ``feature_rule``, from the critic's (already loaded) weights; a ValueError when they do not
    fit."""
    n = site.n_cutters
    network = CandidateCritic(n * len(critic.input_features), len(critic.families), critic.hidden)
    try:
        network.load_state_dict(weights, strict=True)
    except RuntimeError as err:
        raise ValueError(str(err).strip().splitlines()[0]) from None
    wear = site_mean_wear(site)
    inputs = tuple(critic.input_features)

    def critic_inputs(life: np.ndarray, rule_plan: Any) -> np.ndarray:
        # The rule's plan for this very state is known: rule_plan is not computed again.
        return build_observation(inputs, life, wear=wear, rule=lambda _state: rule_plan)

    return CriticRule(
        rule,
        network,
        critic.families,
        margin=critic.margin,
        wear=wear,
        input_features=inputs,
        critic_inputs=critic_inputs,
        horizons=critic.horizons,
        span_horizons=critic.span_horizons,
        life_levels=critic.life_levels,
        inputs_are_observation=True,
    )


class Observer:
    """Cutter lives -> the observation of ``features``: the one builder behind the service's
    ``Checkpoint.observe``, the training env's :class:`FeatureObservation` and research's
    clones, so a policy is asked exactly what it was trained on. One state ``(n,)`` or a batch
    ``(B, n)``; with the default features it returns the lives unchanged (float32)."""

    def __init__(
        self,
        config: SiteConfig,
        features: Sequence[str] = DEFAULT_FEATURES,
        rule: Callable[[np.ndarray], Plan] | None = None,
        critic: Callable[[np.ndarray], Plan] | None = None,
        *,
        history: bool = False,
    ) -> None:
        """``rule``: the history-free rule behind ``rule_plan`` (a checkpoint's
        ``feature_rule``); ``critic``: the ``tbmsim.candidates.CriticRule`` behind
        ``critic_plan`` (a checkpoint's ``feature_critic``, over that rule). Each is dropped
        when its feature is not observed. ``history``: allow ``wear_last_stroke``, which needs
        the life after the last plan at every call (the service has it; an env wrapper does
        not)."""
        features = tuple(features)
        allowed = OBSERVATION_FEATURES if history else HISTORY_FREE_FEATURES
        unknown = [f for f in features if f not in allowed]
        if unknown or not features or len(set(features)) != len(features):
            raise ValueError(f"features {list(features)}: each at most once, from {list(allowed)}")
        if "rule_plan" in features and rule is None:
            raise ValueError("features: rule_plan needs the rule it is built from")
        if "critic_plan" in features and critic is None:
            raise ValueError("features: critic_plan needs the critic it is built from")
        self.features = features
        self.n_cutters = config.n_cutters
        self.wear = site_mean_wear(config) if "strokes_left" in features else None
        self.rule = rule if "rule_plan" in features else None
        self.critic = critic if "critic_plan" in features else None
        # A critic over this very rule starts from the rule's plan: one rule call per state.
        self._critic_over_rule = self.critic is not None and getattr(critic, "rule", None) is rule
        # The recipe's observation is the critic's own inputs and then its plan: where the critic
        # builds its inputs as this observer builds those blocks, they are built once per state
        # and shared (the service asks for one state per request).
        self._critic_inputs_first = (
            self._critic_over_rule
            and getattr(critic, "inputs_are_observation", False)
            and features == (*critic.input_features, "critic_plan")
            and ("strokes_left" not in features or np.array_equal(critic.wear, self.wear))
        )

    @property
    def plain(self) -> bool:
        """True when the observation is the cutter lives alone."""
        return self.features == DEFAULT_FEATURES

    @property
    def uses_history(self) -> bool:
        return "wear_last_stroke" in self.features

    @property
    def size(self) -> int:
        return self.n_cutters * len(self.features)

    def life_offset(self) -> int | None:
        """Where the cutter lives start in the observation (None: not observed)."""
        if "cutter_life" not in self.features:
            return None
        return self.features.index("cutter_life") * self.n_cutters

    def __call__(
        self,
        life: np.ndarray,
        previous_life_after: np.ndarray | None = None,
        *,
        rule_plan: Plan | None = None,
    ) -> np.ndarray:
        """The observation; ``previous_life_after`` feeds ``wear_last_stroke`` (None: 0, the
        start of a drive); ``rule_plan``: the rule's plan for this one state when the caller
        has it already (the advisor's baseline is often the same rule)."""
        if self.plain:
            return np.asarray(life, dtype=np.float32)
        rule, critic = self.rule, self.critic
        one_state = np.ndim(life) == 1
        if not one_state and self._critic_over_rule and previous_life_after is None:
            # State by state, so that each state's rule plan serves both of its blocks.
            return np.stack([self(state) for state in np.asarray(life)])
        if rule_plan is not None and not one_state:
            raise ValueError("rule_plan: only for one state")
        if one_state and (rule_plan is not None or self._critic_over_rule):
            plan = rule_plan
            if plan is None and rule is not None:
                plan = rule(np.asarray(life, dtype=np.float64))
            if plan is not None:
                known = plan
                if rule is not None:
                    rule = lambda _state: known  # noqa: E731 - one plan for both blocks
                if self._critic_inputs_first:
                    return self._with_critic_plan(np.asarray(life, dtype=np.float64), known)
                if critic is not None and self._critic_over_rule:
                    chooser = self.critic
                    critic = lambda state: chooser.plan_given(state, known)  # noqa: E731
        return build_observation(
            self.features,
            life,
            wear=self.wear,
            previous_life_after=previous_life_after,
            rule=rule,
            critic=critic,
        )


    def _with_critic_plan(self, life: np.ndarray, rule_plan: Plan) -> np.ndarray:
        """One state's observation when it is the critic's inputs and then the critic's plan:
        the same values as :func:`build_observation` of all the blocks (each block is cast to
        float32 value by value either way)."""
        inputs = build_observation(
            self.features[:-1], life, wear=self.wear, rule=lambda _state: rule_plan
        )
        plan = self.critic.plan_given(life, rule_plan, inputs)
        observation = np.zeros(inputs.shape[0] + self.n_cutters, dtype=np.float32)
        observation[: inputs.shape[0]] = inputs
        acted = plan.acted_on
        if acted:
            observation[inputs.shape[0] + np.asarray(list(acted))] = 1.0
        return observation


class FeatureObservation(gym.ObservationWrapper):
    """The cutter-changing env observed through an :class:`Observer` (its observation space
    sizes the SB3 networks and the checkpoint's ``observation_shape``); history-free features
    only, since a wrapper does not see the plan that was really carried out."""

    def __init__(self, env: gym.Env, observer: Observer) -> None:
        if observer.uses_history:
            raise ValueError(
                "wear_last_stroke needs the life after the last plan, which an observation "
                "wrapper does not see"
            )
        super().__init__(env)
        self.observer = observer
        self.observation_space = spaces.Box(0.0, 1.0, (observer.size,), dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return self.observer(observation)
