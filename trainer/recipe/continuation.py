"""``trainer retrain`` of a site-recipe model: the recipe's stages again, started from the parent
and taught by what the site's operators did.

- The candidate critic, the TD3 actor and the TD3 critic start from the parent's weights where the
  retrain keeps their shapes (the same cutters and network sizes): a short run refines the parent
  instead of starting over. The rules are tuned afresh for the site (a calibrated site wears
  differently), and the actor is distilled again from the critic's policy on that site.
- The operators' performed plans are demonstrations for the actor where, on sampled futures of
  the site, they score at least the rule's plan for the same state (:func:`score_operator_plans`).
  An operator's plan that scores less is still a stroke the machine bored: it trains the TD3
  critic, which values plans, but the actor does not copy it.
- Every used feedback stroke joins the strokes the TD3 critic is fitted on, with the measured
  next state (the machine's next stored stroke) where the stream has one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tbmsim.actions import Plan, apply_plan
from tbmsim.candidates import CandidateCritic
from tbmsim.checkpoint import Checkpoint, Observer
from tbmsim.config import SiteConfig
from tbmsim.policies import UrgencyRule
from tbmsim.reward import reward
from tbmsim.rollout import futures_rng, sample_futures, urgency_rollout_returns
from trainer.imitation import Demonstrations, decision_targets
from trainer.recipe.actor import ACTOR_FEATURES
from trainer.recipe.preset import RecipePreset
from trainer.recipe.values import Strokes, actor_targets

__all__ = [
    "OperatorStrokes",
    "operator_demonstrations",
    "operator_value_strokes",
    "parent_actor_fits",
    "parent_critic_state",
    "plan_returns",
    "score_operator_plans",
]


@dataclass
class OperatorStrokes:
    """The strokes of the site's stream that operators decided, as ``trainer retrain`` read
    them (one per used feedback row, the decision in force)."""

    feedback_ids: list[int]
    """The feedback row of each stroke."""
    lives: np.ndarray
    """(m, n) the cutter lives the recommendation was made for."""
    plans: list[Plan]
    """The plan the operator performed."""
    rewards: np.ndarray
    """(m,) the reward of that plan on that state."""
    next_lives: np.ndarray
    """(m, n) the next state: measured where the stream has it, else one simulated stroke."""

    def __len__(self) -> int:
        return len(self.feedback_ids)


def plan_returns(
    life: np.ndarray,
    plan: Plan,
    futures,
    rule: UrgencyRule,
    config: SiteConfig,
    terminal_price: float,
) -> np.ndarray:
    """The return of ``plan`` now, then the urgency rule, on each future: (K,).

    The rollout kernel renews cutters; a plan that also moves cutters is rolled out from the
    state after it, and the difference its replacements and moves make to the reward of stroke 0
    (where alone they are priced) is added. That is exact unless stroke 0 ends in a bearing
    failure, whose reward ignores the plan's costs."""
    params = {"horizon": rule.horizon, "urgency": rule.urgency, "span_bonus": rule.span_bonus}
    wear = np.asarray(rule.wear, dtype=np.float64)
    n = config.n_cutters
    mask = np.zeros((1, n), dtype=bool)
    if not plan.moves:
        mask[0, list(plan.replace)] = True
        return urgency_rollout_returns(
            life, mask, futures, params, wear, config, terminal_price
        )[0]
    outcome = apply_plan(np.asarray(life, dtype=np.float64), plan)
    base = urgency_rollout_returns(
        outcome.state, mask, futures, params, wear, config, terminal_price
    )[0]
    priced = reward(outcome.state, outcome.replaced, outcome.moved, False, config)
    unpriced = reward(outcome.state, [], [], False, config)
    return base + (priced - unpriced)


def score_operator_plans(
    operators: OperatorStrokes,
    rule: UrgencyRule,
    config: SiteConfig,
    preset: RecipePreset,
    seed: int,
) -> list[dict]:
    """Each operator plan against the rule's plan for the same state, on the same
    ``preset.futures`` sampled futures of ``preset.rollout_horizon`` strokes (seeded by ``seed``
    and the state): one row per stroke with both mean returns and whether the operator's plan
    is kept as a demonstration (it scores at least the rule's). A plan equal to the rule's is
    kept without a rollout."""
    rows = []
    for feedback_id, life, plan in zip(
        operators.feedback_ids, operators.lives, operators.plans, strict=True
    ):
        rule_plan = rule(life)
        if plan == rule_plan:
            rows.append({"feedback_id": feedback_id, "same_as_rule": True, "kept": True,
                         "operator_return": None, "rule_return": None})
            continue
        futures = sample_futures(
            config, futures_rng(seed, life), preset.futures, preset.rollout_horizon
        )
        mine = float(plan_returns(life, plan, futures, rule, config, preset.terminal_price).mean())
        theirs = float(
            plan_returns(life, rule_plan, futures, rule, config, preset.terminal_price).mean()
        )
        rows.append({"feedback_id": feedback_id, "same_as_rule": False, "kept": mine >= theirs,
                     "operator_return": mine, "rule_return": theirs})
    return rows


def operator_demonstrations(
    operators: OperatorStrokes, kept: Sequence[bool], observer: Observer
) -> Demonstrations | None:
    """The kept operator plans as demonstrations for the actor (None: none kept)."""
    index = np.flatnonzero(np.asarray(kept, dtype=bool))
    if len(index) == 0:
        return None
    n = operators.lives.shape[1]
    return Demonstrations(
        np.asarray(observer(operators.lives[index]), dtype=np.float32),
        decision_targets([operators.plans[k] for k in index], n),
    )


def operator_value_strokes(
    operators: OperatorStrokes, observer: Observer, actor_mu
) -> Strokes:
    """The operators' strokes as transitions for the TD3 critic: the performed plan, its reward,
    the next state and the actor's plan there."""
    n = operators.lives.shape[1]
    obs = np.asarray(observer(operators.lives), dtype=np.float32)
    next_obs = np.asarray(observer(operators.next_lives), dtype=np.float32)
    return Strokes(
        obs,
        np.stack([plan.to_targets(n) for plan in operators.plans]).astype(np.int16),
        np.asarray(operators.rewards, dtype=np.float64),
        next_obs,
        actor_targets(actor_mu, next_obs, n).astype(np.int16),
    )


def parent_actor_fits(parent: Checkpoint, config: SiteConfig, preset: RecipePreset) -> bool:
    """True when the parent's TD3 agent has the shapes this run builds: its weights can start
    the actor and the TD3 critic."""
    manifest = parent.manifest
    return (
        manifest.recipe is not None
        and parent.n_cutters == config.n_cutters
        and tuple(manifest.observation_features) == ACTOR_FEATURES
        and list(manifest.net_arch) == list(preset.net_arch)
        and list(manifest.critic_arch or manifest.net_arch) == list(preset.net_arch)
        and manifest.activation == "relu"
    )


def parent_critic_state(
    parent: Checkpoint, in_size: int, families: Sequence[str], hidden: int
) -> dict | None:
    """The parent's candidate critic's weights when they fit the critic this run fits (the same
    inputs, as many candidate families and the same width), else None.

    The families' horizons scale with the site's wear (``scale_horizons``), so on a calibrated
    site their names change while each keeps its place: "renew what fails within the k-th
    horizon" means the same share of a cutter's life."""
    rule = parent.observer.critic
    network = getattr(rule, "critic", None)
    if network is None or len(getattr(rule, "families", [])) != len(families):
        return None
    fresh = CandidateCritic(in_size, len(families), hidden).state_dict()
    state = network.state_dict()
    if state.keys() != fresh.keys() or any(
        state[k].shape != fresh[k].shape for k in fresh
    ):
        return None
    return {k: v.detach().clone() for k, v in state.items()}
