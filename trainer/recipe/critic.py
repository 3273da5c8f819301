"""Stage 2 of the site recipe: a critic over candidate plans, regressed on rollout advantages.

At every entry stroke of rule-driven training episodes the candidate plans of
:func:`tbmsim.candidates.candidate_plans` are scored on sampled futures (each plan now, then the
base rule; :func:`tbmsim.rollout.urgency_rollout_returns`), and a small network learns each
family's mean advantage over the rule's own plan from the state. Acting on the regression
averages the noise of single states' rollouts: the rollout policy itself beat the rule by +0.16
per episode on validation seeds, but an actor distilled from its per-state winners fell below
the rule, while the critic's policy held +0.09 on held-out seeds (docs/agent.md, section 7.3).
The margin a candidate needs to overrule the rule's plan is chosen on validation seeds.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from tbmsim.candidates import CandidateCritic, CriticRule, candidate_plans, family_names
from tbmsim.checkpoint import build_observation
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import evaluate, paired_difference
from tbmsim.policies import UrgencyRule
from tbmsim.rollout import futures_rng, sample_futures, urgency_rollout_returns
from tbmsim.rules_tuning import wear_scale
from trainer.recipe.preset import RecipePreset

__all__ = [
    "CRITIC_FEATURES",
    "CandidateFamilies",
    "Labels",
    "critic_policy",
    "fit_critic",
    "label_episodes",
]

# The critic reads the state as the actor does, minus its own plan: history-free blocks the
# service rebuilds from a request.
CRITIC_FEATURES: tuple[str, ...] = ("cutter_life", "rule_plan", "strokes_left")


@dataclass(frozen=True)
class CandidateFamilies:
    """The candidate families' stroke horizons and life levels for one site."""

    horizons: tuple[float, ...]
    span_horizons: tuple[float, ...]
    life_levels: tuple[float, ...]

    @classmethod
    def for_site(cls, preset: RecipePreset, config: SiteConfig) -> CandidateFamilies:
        """The preset's families; with ``scale_horizons`` the stroke horizons follow the site's
        outer-cutter life (:func:`tbmsim.rules_tuning.wear_scale`, exactly 1 on the default
        site), so a head whose cutters last 5 strokes gets candidates for 5 strokes, not 50."""
        scale = wear_scale(config) if preset.scale_horizons else 1.0

        def scaled(values: Sequence[float]) -> tuple[float, ...]:
            # Rounded so the manifest shows plain numbers; duplicates would be one family twice.
            return tuple(sorted({round(float(v) * scale, 3) for v in values}))

        return cls(scaled(preset.horizons), scaled(preset.span_horizons), tuple(preset.life_levels))

    @property
    def names(self) -> list[str]:
        return family_names(self.horizons, self.span_horizons, self.life_levels)


@dataclass
class Labels:
    """Every non-rule candidate of every labelled entry state: the state's critic input (row
    ``state`` of ``features``), the candidate's family and its mean advantage over the rule's
    plan on the sampled futures."""

    features: np.ndarray
    state: np.ndarray
    family: np.ndarray
    advantage: np.ndarray
    entries: int
    episodes: int = 1

    def __len__(self) -> int:
        return len(self.advantage)

    @classmethod
    def join(cls, parts: Sequence[Labels]) -> Labels:
        offsets = np.cumsum([0, *[len(p.features) for p in parts[:-1]]])
        return cls(
            np.concatenate([p.features for p in parts]),
            np.concatenate([p.state + off for p, off in zip(parts, offsets, strict=True)]),
            np.concatenate([p.family for p in parts]),
            np.concatenate([p.advantage for p in parts]),
            sum(p.entries for p in parts),
            sum(p.episodes for p in parts),
        )


# Set in the parent before the labelling processes fork, so they inherit the site and the rule
# without pickling them.
_SHARED: dict = {}


def _label_one(seed: int) -> Labels:
    config: SiteConfig = _SHARED["config"]
    rule: UrgencyRule = _SHARED["rule"]
    families: CandidateFamilies = _SHARED["families"]
    preset: RecipePreset = _SHARED["preset"]
    wear = np.asarray(rule.wear, dtype=np.float64)
    index = {name: k for k, name in enumerate(families.names)}
    params = {"horizon": rule.horizon, "urgency": rule.urgency, "span_bonus": rule.span_bonus}
    env = CutterChangingEnv(config=config)
    life, _ = env.reset(seed=seed)
    features, state_of, family, advantage = [], [], [], []
    n = config.n_cutters
    for _ in range(config.strokes_per_episode):
        state = np.asarray(life, dtype=np.float64)
        rule_plan = rule(state)
        if state.min() <= 0.0:
            candidates = candidate_plans(
                state,
                rule_plan,
                wear,
                families.horizons,
                families.span_horizons,
                families.life_levels,
            )
            if len(candidates) > 1:
                masks = np.zeros((len(candidates), n), dtype=bool)
                for row, candidate in zip(masks, candidates, strict=True):
                    row[list(candidate.plan.replace)] = True
                futures = sample_futures(
                    config,
                    futures_rng(_SHARED["seed"], state),
                    preset.futures,
                    preset.rollout_horizon,
                )
                returns = urgency_rollout_returns(
                    state, masks, futures, params, wear, config, preset.terminal_price
                )
                gain = (returns - returns[0]).mean(axis=1)
                features.append(
                    build_observation(
                        CRITIC_FEATURES, state, wear=wear, rule=lambda _s, plan=rule_plan: plan
                    )
                )
                for candidate, value in zip(candidates[1:], gain[1:], strict=True):
                    state_of.append(len(features) - 1)
                    family.append(index[candidate.name])
                    advantage.append(float(value))
        life, *_ = env.step_plan(rule_plan)
    size = len(CRITIC_FEATURES) * n
    return Labels(
        np.asarray(features, dtype=np.float32).reshape(-1, size),
        np.asarray(state_of, dtype=np.int64),
        np.asarray(family, dtype=np.int64),
        np.asarray(advantage, dtype=np.float64),
        len(features),
    )


def label_episodes(
    config: SiteConfig,
    rule: UrgencyRule,
    families: CandidateFamilies,
    preset: RecipePreset,
    seeds: Sequence[int],
    *,
    seed: int,
    on_episode: Callable[[], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> Labels:
    """Labels of the entry strokes of one rule-driven episode per seed, in seed order, from
    ``preset.workers`` processes. ``stop`` returning True ends the labelling with the episodes
    done so far (at least one)."""
    _SHARED.update(config=config, rule=rule, families=families, preset=preset, seed=seed)
    parts: list[Labels] = []

    def take(part: Labels) -> bool:
        parts.append(part)
        if on_episode is not None:
            on_episode()
        return stop is not None and stop()

    if preset.workers <= 1 or len(seeds) == 1:
        for s in seeds:
            if take(_label_one(s)):
                break
    else:
        with multiprocessing.get_context("fork").Pool(preset.workers) as pool:
            for part in pool.imap(_label_one, list(seeds), chunksize=1):
                if take(part):
                    pool.terminate()
                    break
    return Labels.join(parts)


def fit_critic(
    labels: Labels,
    families: Sequence[str],
    steps: int,
    seed: int,
    hidden: int,
    start: dict | None = None,
) -> CandidateCritic:
    """Regress each labelled candidate's advantage from its state (minibatches of 256);
    ``start``: weights to begin from (``trainer retrain``: the parent's critic)."""
    torch.manual_seed(seed)
    x = torch.as_tensor(labels.features, dtype=torch.float32)
    state = torch.as_tensor(labels.state)
    family = torch.as_tensor(labels.family)
    y = torch.as_tensor(labels.advantage, dtype=torch.float32)
    critic = CandidateCritic(x.shape[1], len(families), hidden)
    if start is not None:
        critic.load_state_dict(start, strict=True)
    if len(y) == 0:
        return critic.eval()
    optimizer = torch.optim.Adam(critic.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        batch = torch.randint(len(y), (256,), generator=generator)
        predicted = critic(x[state[batch]]).gather(1, family[batch, None])[:, 0]
        loss = nn.functional.mse_loss(predicted, y[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return critic.eval()


def critic_policy(
    critic: CandidateCritic,
    families: CandidateFamilies,
    margin: float,
    rule: UrgencyRule,
) -> CriticRule:
    """``rule`` with each entry's plan chosen by ``critic`` (a ``tbmsim.candidates.CriticRule``,
    the policy behind the ``critic_plan`` observation feature)."""
    wear = np.asarray(rule.wear, dtype=np.float64)
    return CriticRule(
        rule,
        critic,
        families.names,
        margin=margin,
        wear=wear,
        input_features=CRITIC_FEATURES,
        critic_inputs=lambda life, rule_plan: build_observation(
            CRITIC_FEATURES, life, wear=wear, rule=lambda _s: rule_plan
        ),
        horizons=families.horizons,
        span_horizons=families.span_horizons,
        life_levels=families.life_levels,
        inputs_are_observation=True,
    )


def choose_margin(
    critic: CandidateCritic,
    families: CandidateFamilies,
    rule: UrgencyRule,
    config: SiteConfig,
    margins: Sequence[float],
    validation_seed: int,
    episodes: int,
) -> tuple[float, list[dict]]:
    """The margin whose critic policy scores most against the rule on the validation seeds,
    with every margin's paired difference."""
    baseline = evaluate(rule, config, episodes, validation_seed)
    tried = []
    for margin in margins:
        policy = critic_policy(critic, families, margin, rule)
        result = evaluate(policy, config, episodes, validation_seed)
        tried.append(
            {
                "margin": float(margin),
                "mean": float(result.reward.mean),
                "minus_rule": paired_difference(result, baseline),
                "overruled_per_episode": policy.overruled / episodes,
            }
        )
    best = max(tried, key=lambda row: row["minus_rule"]["mean"])
    return best["margin"], tried
