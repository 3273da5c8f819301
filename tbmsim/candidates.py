"""Candidate plans for a cutterhead entry, and a learned critic that picks among them.

At a stroke where a rule enters the cutterhead, :func:`candidate_plans` lists a few distinct
replacement plans: the rule's own first, then families such as "renew the cutters at 0 and every
cutter that mean wear would wear out within 50 strokes". A :class:`CandidateCritic` is a small
network that predicts, from the state, how much each family's plan would gain over the rule's
own plan (regressed on rollout advantages by ``research.candidate_critic``). A
:class:`CriticRule` is the rule with each entry's plan chosen by such a critic: a history-free
``life -> Plan`` policy that a checkpoint rebuilds from its manifest (``feature_critic``) to
give the actor its ``critic_plan`` observation feature.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numba
import numpy as np
import torch
from torch import nn

from tbmsim.actions import Plan

__all__ = [
    "Candidate",
    "CandidateCritic",
    "CriticRule",
    "candidate_masks",
    "candidate_plans",
    "family_names",
]


# The families a caller gets without naming any (candidate_plans, candidate_masks).
HORIZONS = (10, 25, 50, 100, 200)
SPAN_HORIZONS = (100, 300)
LIFE_LEVELS = (0.3, 0.5)


@dataclass(frozen=True)
class Candidate:
    """A plan to score, with the name of the family it comes from."""

    name: str
    plan: Plan


def family_names(
    horizons: Sequence[float],
    span_horizons: Sequence[float],
    life_levels: Sequence[float],
    fills: Sequence[tuple[float, float]] = (),
) -> list[str]:
    """The names of :func:`candidate_plans`' families after the rule's own, in order."""
    return list(
        _families(tuple(horizons), tuple(span_horizons), tuple(life_levels), _pairs(fills)).names
    )


def _pairs(fills: Sequence[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    return tuple((float(h), float(f)) for h, f in fills)


@dataclass(frozen=True)
class _Families:
    """The candidate families of one set of horizons and levels, as the arrays the compiled
    masks (:func:`_family_masks`) read: read-only, float64, one value per family."""

    names: tuple[str, ...]
    horizons: np.ndarray
    span_horizons: np.ndarray
    life_levels: np.ndarray
    fill_soon: np.ndarray
    fill_within: np.ndarray


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _family_masks(
    life, wear, horizons, span_horizons, life_levels, fill_soon, fill_within, masks
):  # pragma: no cover - compiled; checked against the families spelled out in numpy
    """Row by row the cutters each family renews (:func:`candidate_plans`' docstring), every row
    with the cutters at 0: "broken", then each horizon, each span horizon, each life level and
    each fill, in that order."""
    n = life.shape[0]
    # Strokes each cutter lasts at mean wear; 0 for a cutter at 0 (a cutter that never wears
    # lasts forever: life / 0 is inf).
    left = np.empty(n, dtype=np.float64)
    lo, hi = -1, -1
    for i in range(n):
        if life[i] <= 0.0:
            left[i] = 0.0
            if lo < 0:
                lo = i
            hi = i
        else:
            left[i] = life[i] / wear[i]
    if lo < 0:
        lo, hi = 0, n - 1
    row = 0
    for i in range(n):
        masks[row, i] = life[i] <= 0.0
    row += 1
    for h in range(horizons.shape[0]):
        for i in range(n):
            masks[row, i] = life[i] <= 0.0 or left[i] < horizons[h]
        row += 1
    for h in range(span_horizons.shape[0]):
        for i in range(n):
            masks[row, i] = life[i] <= 0.0 or (lo <= i <= hi and left[i] < span_horizons[h])
        row += 1
    for v in range(life_levels.shape[0]):
        for i in range(n):
            masks[row, i] = life[i] <= 0.0 or life[i] < life_levels[v]
        row += 1
    for f in range(fill_soon.shape[0]):
        first, last = -1, -1
        for i in range(n):
            if life[i] <= 0.0 or left[i] < fill_soon[f]:
                if first < 0:
                    first = i
                last = i
        for i in range(n):
            base = life[i] <= 0.0 or left[i] < fill_soon[f]
            masks[row, i] = base or (first <= i <= last and left[i] < fill_within[f])
        row += 1


@functools.lru_cache(maxsize=64)
def _families(
    horizons: tuple[float, ...],
    span_horizons: tuple[float, ...],
    life_levels: tuple[float, ...],
    fills: tuple[tuple[float, float], ...] = (),
) -> _Families:
    def array(values: Sequence[float]) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        values.flags.writeable = False
        return values

    names = (
        ("broken",)
        + tuple(f"fails<{h:g}" for h in horizons)
        + tuple(f"span fails<{h:g}" for h in span_horizons)
        + tuple(f"life<{level:g}" for level in life_levels)
        + tuple(f"fails<{h:g} fill<{f:g}" for h, f in fills)
    )
    return _Families(
        names,
        array(horizons),
        array(span_horizons),
        array(life_levels),
        array([soon for soon, _ in fills]),
        array([within for _, within in fills]),
    )


def candidate_plans(
    life: np.ndarray,
    rule_plan: Plan,
    wear: np.ndarray,
    horizons: Sequence[float] = HORIZONS,
    span_horizons: Sequence[float] = SPAN_HORIZONS,
    life_levels: Sequence[float] = LIFE_LEVELS,
    fills: Sequence[tuple[float, float]] = (),
) -> list[Candidate]:
    """Distinct plans for an entry: the rule's first, then renew the cutters at 0 alone, with
    every cutter failing within h strokes at mean wear (``horizons``), with those failing within
    h that lie inside the span the entry covers anyway (``span_horizons``: they add only the
    small replacement penalty), with every cutter below a life level (``life_levels``), and
    for each pair (h, f) of ``fills`` with every cutter failing within h strokes and then every
    cutter failing within f strokes inside the span those cover (the span the entry pays for
    anyway, filled). A family whose plan equals an earlier one is left out. Moves are not
    offered: a move costs beta (0.65) of a cutter's weight against alpha (0.1) for a
    replacement and has never paid in this site."""
    distinct = candidate_masks(life, rule_plan, wear, horizons, span_horizons, life_levels, fills)
    return [Candidate("rule", rule_plan)] + [
        Candidate(name, _renewing(mask)) for name, mask in distinct
    ]


def _renewing(mask: np.ndarray) -> Plan:
    return Plan.from_sorted(tuple(np.flatnonzero(mask).tolist()))


def candidate_masks(
    life: np.ndarray,
    rule_plan: Plan,
    wear: np.ndarray,
    horizons: Sequence[float] = HORIZONS,
    span_horizons: Sequence[float] = SPAN_HORIZONS,
    life_levels: Sequence[float] = LIFE_LEVELS,
    fills: Sequence[tuple[float, float]] = (),
) -> list[tuple[str, np.ndarray]]:
    """:func:`candidate_plans` after the rule's own, without building the plans: each distinct
    family's name with the cutters its plan renews (a boolean row). A critic that picks one
    family needs the one plan only."""
    families = _families(
        tuple(horizons), tuple(span_horizons), tuple(life_levels), _pairs(fills)
    )
    life = np.ascontiguousarray(life, dtype=np.float64)
    wear = np.ascontiguousarray(wear, dtype=np.float64)
    if life.ndim != 1 or wear.shape != life.shape:
        raise ValueError(
            f"life and wear: one value per cutter each, got shapes {life.shape} and {wear.shape}"
        )
    n = len(life)
    masks = np.empty((len(families.names), n), dtype=np.bool_)
    # One compiled pass for all the families (each numpy call here costs about a microsecond,
    # and this runs per request at an entry).
    _family_masks(
        life, wear, families.horizons, families.span_horizons, families.life_levels,
        families.fill_soon, families.fill_within, masks,
    )
    rule_mask = np.zeros(n, dtype=bool)
    rule_mask[list(rule_plan.replace)] = True
    seen = {rule_mask.tobytes()}
    distinct = []
    for name, mask in zip(families.names, masks, strict=True):
        key = mask.tobytes()
        if key not in seen:
            seen.add(key)
            distinct.append((name, mask))
    return distinct


class CandidateCritic(nn.Module):
    """Predicted advantage of each candidate family over the rule's plan, from the state."""

    def __init__(self, in_size: int, families: int, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_size, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, families),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


class CriticRule:
    """A rule with each of its entries' plans chosen by a :class:`CandidateCritic`.

    Outside entry strokes (no cutter at 0) it does what the rule does. At an entry it lists the
    candidates, asks the critic for each non-rule family's predicted advantage and takes the
    best one when it exceeds ``margin`` (per episode reward), else the rule's own plan. It reads
    the state alone, never the last stroke, so a request without history gets the same plan as
    one with it.
    """

    uses_history: ClassVar[bool] = False

    def __init__(
        self,
        rule: Callable[[np.ndarray], Plan],
        critic: CandidateCritic,
        families: Sequence[str],
        *,
        margin: float,
        wear: np.ndarray,
        input_features: Sequence[str],
        critic_inputs: Callable[[np.ndarray, Plan], np.ndarray],
        horizons: Sequence[float],
        span_horizons: Sequence[float],
        life_levels: Sequence[float],
        inputs_are_observation: bool = False,
    ) -> None:
        """``critic_inputs``: the critic's input vector (float32) for a state and the rule's plan
        for it (computed once per state), the observation blocks ``input_features`` it was
        trained on; ``wear``: the site's mean wear per stroke per cutter (for the candidates).
        ``inputs_are_observation``: True when ``critic_inputs`` is exactly
        ``build_observation(input_features, life, wear=wear, rule=<the rule's plan>)``; an
        observation that starts with those blocks then hands them over (``inputs``) instead of
        having them built twice per request."""
        expected = family_names(horizons, span_horizons, life_levels)
        if list(families) != expected:
            raise ValueError(f"families {list(families)} do not match the candidates {expected}")
        self.rule = rule
        self.critic = critic.eval()
        # Called per request at an entry, on one state: a numpy forward of the small layers
        # costs a fraction of torch's per-operation dispatch. float32 as in the module; the
        # plans it picks equal the module's (tests/tbmsim/test_checkpoint_critic_plan.py).
        # The arrays share the parameters' memory, so they follow the module's weights.
        self._layers = [
            (layer.weight.detach().numpy(), layer.bias.detach().numpy())
            for layer in critic.net
            if isinstance(layer, nn.Linear)
        ]
        self.families = list(families)
        self.index = {name: k for k, name in enumerate(self.families)}
        self.margin = float(margin)
        self.wear = np.asarray(wear, dtype=np.float64)
        self.input_features = tuple(input_features)
        self.critic_inputs = critic_inputs
        self.horizons = tuple(horizons)
        self.span_horizons = tuple(span_horizons)
        self.life_levels = tuple(life_levels)
        self.inputs_are_observation = bool(inputs_are_observation)
        self.overruled = 0

    @property
    def name(self) -> str:
        rule = getattr(self.rule, "name", "rule")
        return f"critic-over-candidates({rule}, margin={self.margin:g})"

    def reset(self) -> None:
        pass

    def remember(self, life_after_last_plan: np.ndarray) -> None:
        """History-free: nothing to remember (the rules' interface)."""

    def scored_candidates(
        self,
        life: np.ndarray,
        rule_plan: Plan | None = None,
        inputs: np.ndarray | None = None,
    ) -> list[tuple[Candidate, float]]:
        """Every candidate of an entry state with its predicted advantage (the rule's: 0);
        ``rule_plan``: the rule's plan for this state when the caller has it already;
        ``inputs``: ``critic_inputs(life, rule_plan)`` when the caller has built them."""
        life = np.asarray(life, dtype=np.float64)
        if rule_plan is None:
            rule_plan = self.rule(life)
        candidates = candidate_plans(
            life, rule_plan, self.wear, self.horizons, self.span_horizons, self.life_levels
        )
        if len(candidates) == 1:
            return [(candidates[0], 0.0)]
        if inputs is None:
            inputs = self.critic_inputs(life, rule_plan)
        predicted = self.predict(inputs)
        return [(candidates[0], 0.0)] + [
            (c, float(predicted[self.index[c.name]])) for c in candidates[1:]
        ]

    def predict(self, features: np.ndarray) -> np.ndarray:
        """The critic's predicted advantage of each family for one input vector (float32)."""
        hidden = np.asarray(features, dtype=np.float32)
        last = len(self._layers) - 1
        for k, (weight, bias) in enumerate(self._layers):
            hidden = hidden @ weight.T + bias
            if k < last:
                np.maximum(hidden, 0.0, out=hidden)
        return hidden

    def __call__(self, observation: np.ndarray) -> Plan:
        return self.plan_given(observation, None)

    def plan_given(
        self, observation: np.ndarray, rule_plan: Plan | None, inputs: np.ndarray | None = None
    ) -> Plan:
        """The plan for a state whose rule plan the caller may know already (None: not), and
        perhaps the critic's inputs for it (:meth:`scored_candidates`)."""
        life = np.asarray(observation, dtype=np.float64)
        if rule_plan is None:
            rule_plan = self.rule(life)
        if life.min() > 0.0:
            return rule_plan
        # scored_candidates' choice, with only the chosen family's plan built (per request).
        families = candidate_masks(
            life, rule_plan, self.wear, self.horizons, self.span_horizons, self.life_levels
        )
        if not families:
            return rule_plan
        if inputs is None:
            inputs = self.critic_inputs(life, rule_plan)
        predicted = self.predict(inputs)
        values = [float(predicted[self.index[name]]) for name, _ in families]
        best = int(np.argmax(values))
        if values[best] > self.margin:
            self.overruled += 1
            return _renewing(families[best][1])
        return rule_plan

    def describe(self) -> dict[str, Any]:
        """The parameters a manifest's ``feature_critic`` records (besides the weights file)."""
        return {
            "input_features": list(self.input_features),
            "families": list(self.families),
            "hidden": int(self.critic.net[0].out_features),
            "margin": self.margin,
            "horizons": [float(h) for h in self.horizons],
            "span_horizons": [float(h) for h in self.span_horizons],
            "life_levels": [float(level) for level in self.life_levels],
        }
