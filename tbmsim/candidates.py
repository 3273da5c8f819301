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

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from tbmsim.actions import Plan

__all__ = [
    "Candidate",
    "CandidateCritic",
    "CriticRule",
    "candidate_plans",
    "family_names",
]


@dataclass(frozen=True)
class Candidate:
    """A plan to score, with the name of the family it comes from."""

    name: str
    plan: Plan


def family_names(
    horizons: Sequence[float], span_horizons: Sequence[float], life_levels: Sequence[float]
) -> list[str]:
    """The names of :func:`candidate_plans`' families after the rule's own, in order."""
    return (
        ["broken"]
        + [f"fails<{h:g}" for h in horizons]
        + [f"span fails<{h:g}" for h in span_horizons]
        + [f"life<{level:g}" for level in life_levels]
    )


def candidate_plans(
    life: np.ndarray,
    rule_plan: Plan,
    wear: np.ndarray,
    horizons: Sequence[float] = (10, 25, 50, 100, 200),
    span_horizons: Sequence[float] = (100, 300),
    life_levels: Sequence[float] = (0.3, 0.5),
) -> list[Candidate]:
    """Distinct plans for an entry: the rule's first, then renew the cutters at 0 alone, with
    every cutter failing within h strokes at mean wear (``horizons``), with those failing within
    h that lie inside the span the entry covers anyway (``span_horizons``: they add only the
    small replacement penalty), and with every cutter below a life level (``life_levels``).
    A family whose plan equals an earlier one is left out. Moves are not offered: a move costs
    beta (0.65) of a cutter's weight against alpha (0.1) for a replacement and has never paid
    in this site."""
    life = np.asarray(life, dtype=np.float64)
    zero = life <= 0.0
    with np.errstate(divide="ignore"):
        strokes_left = np.where(zero, 0.0, life / np.asarray(wear, dtype=np.float64))
    lo, hi = np.flatnonzero(zero)[[0, -1]] if zero.any() else (0, len(life) - 1)
    inside = np.zeros(len(life), dtype=bool)
    inside[lo : hi + 1] = True
    masks = np.concatenate(
        [
            zero[None, :],
            strokes_left[None, :] < np.asarray(horizons, dtype=np.float64).reshape(-1, 1),
            inside
            & (strokes_left[None, :] < np.asarray(span_horizons, dtype=np.float64).reshape(-1, 1)),
            life[None, :] < np.asarray(life_levels, dtype=np.float64).reshape(-1, 1),
        ]
    )
    masks |= zero
    out = [Candidate("rule", rule_plan)]
    rule_mask = np.zeros(len(life), dtype=bool)
    rule_mask[list(rule_plan.replace)] = True
    seen = {rule_mask.tobytes()}
    # Runs per request at an entry: a Plan is built only for a family's first distinct mask.
    for name, mask in zip(family_names(horizons, span_horizons, life_levels), masks, strict=True):
        key = mask.tobytes()
        if key not in seen:
            seen.add(key)
            out.append(Candidate(name, Plan(tuple(np.flatnonzero(mask).tolist()))))
    return out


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
    ) -> None:
        """``critic_inputs``: the critic's input vector (float32) for a state and the rule's plan
        for it (computed once per state), the observation blocks ``input_features`` it was
        trained on; ``wear``: the site's mean wear per stroke per cutter (for the candidates)."""
        expected = family_names(horizons, span_horizons, life_levels)
        if list(families) != expected:
            raise ValueError(f"families {list(families)} do not match the candidates {expected}")
        self.rule = rule
        self.critic = critic.eval()
        # Called per request at an entry: the layers' functional form skips the module
        # machinery (same kernels, the same numbers).
        self._layers = [
            (layer.weight.detach(), layer.bias.detach())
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
        self, life: np.ndarray, rule_plan: Plan | None = None
    ) -> list[tuple[Candidate, float]]:
        """Every candidate of an entry state with its predicted advantage (the rule's: 0);
        ``rule_plan``: the rule's plan for this state when the caller has it already."""
        life = np.asarray(life, dtype=np.float64)
        if rule_plan is None:
            rule_plan = self.rule(life)
        candidates = candidate_plans(
            life, rule_plan, self.wear, self.horizons, self.span_horizons, self.life_levels
        )
        if len(candidates) == 1:
            return [(candidates[0], 0.0)]
        hidden = torch.as_tensor(np.asarray(self.critic_inputs(life, rule_plan), dtype=np.float32))
        with torch.inference_mode():
            for k, (weight, bias) in enumerate(self._layers):
                hidden = F.linear(hidden, weight, bias)
                if k < len(self._layers) - 1:
                    hidden = torch.relu(hidden)
            predicted = hidden.numpy()
        return [(candidates[0], 0.0)] + [
            (c, float(predicted[self.index[c.name]])) for c in candidates[1:]
        ]

    def __call__(self, observation: np.ndarray) -> Plan:
        return self.plan_given(observation, None)

    def plan_given(self, observation: np.ndarray, rule_plan: Plan | None) -> Plan:
        """The plan for a state whose rule plan the caller may know already (None: not)."""
        life = np.asarray(observation, dtype=np.float64)
        if life.min() > 0.0:
            return self.rule(life) if rule_plan is None else rule_plan
        scored = self.scored_candidates(life, rule_plan)
        if len(scored) == 1:
            return scored[0][0].plan
        values = [value for _, value in scored[1:]]
        best = int(np.argmax(values))
        if values[best] > self.margin:
            self.overruled += 1
            return scored[1 + best][0].plan
        return scored[0][0].plan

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
