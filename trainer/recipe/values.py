"""Stage 4 of the site recipe: the TD3 critic trained for the fixed actor (policy evaluation).

The actor of stage 3 is held fixed and the SB3 TD3 agent's twin critic learns Q(s, a) of that
actor: ``y = r + gamma * mean(Q1', Q2')(s', pi(s'))`` with Polyak targets, TD3's critic update
without an actor step (and with the twins' mean in place of their minimum). The strokes come
from episodes the actor drives on training seeds; at a share of the strokes where the plans
differ the rule's plan or doing nothing is played instead, so that Q of those plans, the
alternatives the service shows beside the model's, is learned on states where they were really
tried.

Plans enter the critic in the canonical encoding of :func:`tbmsim.actions.encode` (+1 at each
acting row's target, -1 elsewhere), the same for the model's, the rule's and no plan, and the
service asks it in the same encoding.

Which plan to advise (``value_margin``): where the rule's plan differs from the model's, the
service advises the rule's when its value leads by more than the margin. The margin is chosen on
validation seeds by playing that advice, and only a margin whose advice beats the model's own
plans there with its 95% interval above 0 is taken; otherwise the margin is one no lead reaches
(1e9): "always the model's plan". Finally the critic's calibration is measured on held-out
states against the Monte-Carlo return of the model's own plans, the policy the critic evaluates.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from tbmsim.actions import LEAVE, Plan, decode_targets, encode_targets
from tbmsim.checkpoint import Observer
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from trainer.recipe.preset import RecipePreset

__all__ = [
    "Strokes",
    "actor_targets",
    "advised_returns",
    "calibrate",
    "drive",
    "fit_values",
]

# Strokes this close to the episode's end are left out of the calibration: their discounted
# return is cut short by the episode's end (gamma^200 is below 1%).
CALIBRATION_TAIL = 200


@dataclass
class Strokes:
    """Transitions (s, plan, r, s', the actor's plan at s') for the critic."""

    obs: np.ndarray
    plan: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    next_plan: np.ndarray

    def __len__(self) -> int:
        return len(self.reward)

    def join(self, other: Strokes) -> Strokes:
        return Strokes(
            np.concatenate([self.obs, other.obs]),
            np.concatenate([self.plan, other.plan]),
            np.concatenate([self.reward, other.reward]),
            np.concatenate([self.next_obs, other.next_obs]),
            np.concatenate([self.next_plan, other.next_plan]),
        )


def actor_targets(actor_mu, obs: np.ndarray, n: int) -> np.ndarray:
    """The per-cutter targets of the deterministic actor's plans for a batch of observations."""
    with torch.inference_mode():
        actions = actor_mu(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    return np.stack([decode_targets(a, n) for a in actions])


def drive(
    actor_mu,
    observer: Observer,
    config: SiteConfig,
    seeds: Sequence[int],
    *,
    explore: float,
    rng: np.random.Generator,
) -> Strokes:
    """Episodes the actor drives; at a share ``explore`` of the strokes where the rule's plan or
    no plan differs from the actor's, one of those is played instead."""
    n = config.n_cutters
    envs = [CutterChangingEnv(config=config) for _ in seeds]
    life = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds, strict=True)])
    obs = observer(life)
    mine = actor_targets(actor_mu, obs, n)
    keep: dict[str, list] = {k: [] for k in ("obs", "plan", "reward", "next_obs", "next_plan")}
    for _ in range(config.strokes_per_episode):
        played = mine.copy()
        for k, state in enumerate(life):
            alternatives = []
            rule_targets = observer.rule(state).to_targets(n)
            if not np.array_equal(rule_targets, mine[k]):
                alternatives.append(rule_targets)
            if (mine[k] != LEAVE).any():
                alternatives.append(np.full(n, LEAVE))
            if alternatives and rng.random() < explore:
                played[k] = alternatives[int(rng.integers(len(alternatives)))]
        rewards = np.empty(len(envs))
        nxt = []
        for k, env in enumerate(envs):
            state, rewards[k], *_ = env.step_plan(Plan.from_targets(played[k]))
            nxt.append(state)
        life = np.stack(nxt)
        next_obs = observer(life)
        next_mine = actor_targets(actor_mu, next_obs, n)
        keep["obs"].append(obs)
        keep["plan"].append(played)
        keep["reward"].append(rewards)
        keep["next_obs"].append(next_obs)
        keep["next_plan"].append(next_mine)
        obs, mine = next_obs, next_mine
    return Strokes(
        np.concatenate(keep["obs"]).astype(np.float32),
        np.concatenate(keep["plan"]).astype(np.int16),
        np.concatenate(keep["reward"]),
        np.concatenate(keep["next_obs"]).astype(np.float32),
        np.concatenate(keep["next_plan"]).astype(np.int16),
    )


def _last_layers(critic) -> list[torch.nn.Linear]:
    return [[m for m in q if isinstance(m, torch.nn.Linear)][-1] for q in critic.q_networks]


def fit_values(
    model,
    strokes: Strokes,
    preset: RecipePreset,
    *,
    seed: int,
    on_chunk: Callable[[int, float], None] | None = None,
    stop: Callable[[], bool] | None = None,
    chunk: int = 250,
) -> list[float]:
    """Train ``model``'s TD3 critic on the strokes for ``preset.value_steps`` minibatches;
    returns the mean loss of each chunk. ``stop`` ends the training early."""
    torch.manual_seed(seed)
    critic, target = model.critic, model.critic_target
    gamma = preset.gamma
    # Start every Q at the return of the strokes' mean reward forever, which it is close to
    # (about 42 on the default site): the networks then learn the differences between states
    # and plans instead of spending their first thousand steps on the level.
    level = float(strokes.reward.mean()) / (1.0 - gamma)
    with torch.no_grad():
        for layer in _last_layers(critic):
            layer.bias.fill_(level)
    target.load_state_dict(critic.state_dict())
    optimizer = torch.optim.Adam(critic.parameters(), lr=preset.value_learning_rate)
    obs = torch.as_tensor(strokes.obs)
    next_obs = torch.as_tensor(strokes.next_obs)
    reward = torch.as_tensor(strokes.reward, dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    losses, running = [], []
    critic.train()
    for step in range(preset.value_steps):
        batch = torch.randint(len(strokes), (preset.value_batch_size,), generator=generator)
        index = batch.numpy()
        action = torch.as_tensor(encode_targets(strokes.plan[index]))
        next_action = torch.as_tensor(encode_targets(strokes.next_plan[index]))
        with torch.no_grad():
            # The twins' mean, not TD3's minimum: evaluating a fixed actor has no maximisation
            # to guard against, and the minimum biases every value low.
            q_next = torch.stack(target(next_obs[batch], next_action)).mean(dim=0)[:, 0]
            y = reward[batch] + gamma * q_next
        q1, q2 = critic(obs[batch], action)
        loss = F.mse_loss(q1[:, 0], y) + F.mse_loss(q2[:, 0], y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            for p, p_target in zip(critic.parameters(), target.parameters(), strict=True):
                p_target.mul_(1.0 - preset.value_tau).add_(p, alpha=preset.value_tau)
        running.append(loss.item())
        if (step + 1) % chunk == 0 or step + 1 == preset.value_steps:
            losses.append(float(np.mean(running)))
            running = []
            if on_chunk is not None:
                on_chunk(step + 1, losses[-1])
            if stop is not None and stop():
                break
    critic.eval()
    return losses


def _q(critic, obs: np.ndarray, targets: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        q1, _ = critic(
            torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(encode_targets(targets))
        )
    return q1[:, 0].numpy()


def advised_returns(
    model,
    observer: Observer,
    config: SiteConfig,
    seeds: Sequence[int],
    margins: Sequence[float],
) -> dict[float, np.ndarray]:
    """Episode rewards of the service's advice for each margin: the model's plan, or the
    rule's where it differs and its value (the first critic's) leads by more than the margin."""
    n = config.n_cutters
    out = {}
    for margin in margins:
        envs = [CutterChangingEnv(config=config) for _ in seeds]
        life = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds, strict=True)])
        totals = np.zeros(len(envs))
        for _ in range(config.strokes_per_episode):
            obs = observer(life)
            mine = actor_targets(model.actor.mu, obs, n)
            played = mine.copy()
            rules = np.stack([observer.rule(state).to_targets(n) for state in life])
            differ = np.flatnonzero((rules != mine).any(axis=1))
            if len(differ):
                lead = _q(model.critic, obs[differ], rules[differ]) - _q(
                    model.critic, obs[differ], mine[differ]
                )
                for k in differ[lead > margin]:
                    played[k] = rules[k]
            nxt = []
            for k, env in enumerate(envs):
                state, r, *_ = env.step_plan(Plan.from_targets(played[k]))
                totals[k] += r
                nxt.append(state)
            life = np.stack(nxt)
        out[float(margin)] = totals
    return out


def calibrate(
    model, observer: Observer, config: SiteConfig, seeds: Sequence[int], gamma: float
) -> dict:
    """The first critic's Q of the model's own plans against their discounted Monte-Carlo
    return, on every stroke of held-out episodes but the last :data:`CALIBRATION_TAIL`."""
    n = config.n_cutters
    predicted, actual, entry = [], [], []
    for seed in seeds:
        env = CutterChangingEnv(config=config)
        life, _ = env.reset(seed=int(seed))
        q, rewards, acts = [], [], []
        for _ in range(config.strokes_per_episode):
            obs = observer(life)[None, :]
            mine = actor_targets(model.actor.mu, obs, n)
            q.append(float(_q(model.critic, obs, mine)[0]))
            acts.append(bool((mine[0] != LEAVE).any()))
            life, r, *_ = env.step_plan(Plan.from_targets(mine[0]))
            rewards.append(r)
        returns = np.zeros(len(rewards))
        running = 0.0
        for t in range(len(rewards) - 1, -1, -1):
            running = rewards[t] + gamma * running
            returns[t] = running
        # Short episodes (tests, small sites) keep their first half.
        keep = len(rewards) - min(CALIBRATION_TAIL, len(rewards) // 2)
        predicted.extend(q[:keep])
        actual.extend(returns[:keep])
        entry.extend(acts[:keep])
    predicted_a, actual_a = np.asarray(predicted), np.asarray(actual)
    entries = np.asarray(entry, dtype=bool)

    def summary(mask: np.ndarray) -> dict:
        if mask.sum() < 2:
            return {"states": int(mask.sum())}
        p, a = predicted_a[mask], actual_a[mask]
        corr = float(np.corrcoef(p, a)[0, 1]) if p.std() > 0 and a.std() > 0 else float("nan")
        return {
            "states": int(mask.sum()),
            "correlation": corr,
            "mean_error": float((p - a).mean()),
            "mean_abs_error": float(np.abs(p - a).mean()),
            "mean_return": float(a.mean()),
        }

    return {
        "episodes": len(seeds),
        "first_seed": int(seeds[0]),
        "policy": "the model's own plans",
        "all_states": summary(np.ones(len(predicted_a), dtype=bool)),
        "entry_states": summary(entries),
    }
