"""Behaviour cloning into an SB3 TD3 actor in the paper's encoding: the trainer's imitation core.

The actor keeps the paper's flat ``n*n`` output, decoded with the 0.9 threshold
(:mod:`tbmsim.actions`, docs/model.md 7.2). Plain regression onto a demonstrator's +-1 vectors is
the wrong loss for that decoding: it charges an output's distance from +-1, while what counts is
the side of 0.9 it ends on (a row whose value ends at 0.85 leaves a broken cutter in, one at 0.92
enters for nothing). So every output is treated as a binary decision "above 0.9 or not": a
logistic loss on the pre-tanh value minus atanh(0.9). The demonstrator is queried on the states
the clone itself visits (DAgger), because the clone's own small mistakes lead it to states the
demonstrator never produces.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from tbmsim.actions import ACT_THRESHOLD, LEAVE, Plan
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv

__all__ = [
    "ACT_LOGIT",
    "ActorPolicy",
    "Demonstrations",
    "actor_logits",
    "collect",
    "column_logits",
    "decision_targets",
    "evaluate_actor",
    "fit",
    "init_zero_detectors",
    "snapshot",
    "sync_targets",
    "threshold_loss",
    "training_columns",
]

# The pre-tanh value at which a decoded row starts to act.
ACT_LOGIT = float(np.arctanh(ACT_THRESHOLD))


def actor_logits(actor_mu: nn.Sequential, obs: torch.Tensor) -> torch.Tensor:
    """The pre-tanh output of an SB3 TD3 ``actor.mu`` (all layers but the final Tanh)."""
    return actor_mu[:-1](obs)


def decision_targets(plans: Sequence[Plan], n_cutters: int) -> np.ndarray:
    """Per-cutter targets (``-1`` leave, ``i`` replace, ``j`` move) of each plan, (B, n)."""
    return np.stack([p.to_targets(n_cutters) for p in plans]).astype(np.int64)


def threshold_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    columns: torch.Tensor | None = None,
    acting_weight: float = 4.0,
) -> torch.Tensor:
    """Logistic loss of actor outputs against the decoding threshold.

    ``targets``: (B, n) per-cutter targets; ``logits``: pre-tanh outputs, either all n*n of
    them (``columns`` None) or only the flat indices ``columns`` (B, k or k). The entry
    ``(i, targets[i])`` of an acting row must end above 0.9 and every other entry below it,
    which also makes it the row's argmax. Entries that are no row's target count 1, except on
    the diagonal, where the demonstrator's decisions live: those and the acting entries count
    n times as much, and acting ones ``acting_weight`` times more again, because a missed
    broken cutter costs a whole stroke's reward while a needless entry costs about 0.2.
    """
    batch, n = targets.shape
    if columns is None:
        columns = torch.arange(n * n)
    if columns.ndim == 1:
        columns = columns.expand(batch, -1)
    acting = targets != LEAVE
    flat_target = torch.where(acting, torch.arange(n) * n + targets, torch.full_like(targets, -1))
    on = (columns.unsqueeze(2) == flat_target.unsqueeze(1)).any(dim=2).float()
    diagonal = (columns % (n + 1)) == 0
    weight = torch.where(diagonal, float(n), 1.0) * torch.where(on > 0, acting_weight, 1.0)
    per_entry = F.binary_cross_entropy_with_logits(logits - ACT_LOGIT, on, reduction="none")
    return (per_entry * weight).sum(dim=1).mean() / n


def column_logits(
    actor_mu: nn.Sequential, obs: torch.Tensor, columns: torch.Tensor
) -> torch.Tensor:
    """Pre-tanh actor outputs at the flat indices ``columns`` only (k,): the last layer is
    n*n wide and most of its entries are far below the threshold, so computing just the ones a
    minibatch is trained on makes fitting many times faster."""
    hidden = actor_mu[:-2](obs)
    last: nn.Linear = actor_mu[-2]
    return hidden @ last.weight[columns].T + last.bias[columns]


def training_columns(targets: torch.Tensor, n: int, extra: int, generator: torch.Generator):
    """The diagonal, every acting entry of the minibatch and ``extra`` random others."""
    acting = targets != LEAVE
    rows = torch.nonzero(acting, as_tuple=True)[1]
    chosen = torch.cat(
        [
            torch.arange(n) * (n + 1),
            rows * n + targets[acting],
            torch.randint(0, n * n, (extra,), generator=generator),
        ]
    )
    return torch.unique(chosen)


def init_zero_detectors(
    actor_mu: nn.Sequential, n: int, sharpness: float = 10_000.0, offset: int = 0
) -> None:
    """Start the first n hidden units as "cutter i is at 0" detectors, relu(1 - sharpness*x_i),
    ``x`` being the lives at inputs ``offset .. offset+n-1``.

    Whether any cutter is at exactly 0 decides every entry; a freshly initialised ReLU layer
    needs thousands of steps to grow weights steep enough to tell 0 from 0.01. The units stay
    trainable: this is a starting point, not a fixed feature.
    """
    first: nn.Linear = actor_mu[0]
    if first.out_features < n or first.in_features < offset + n:
        return
    with torch.no_grad():
        first.weight[:n].zero_()
        first.weight[:n, offset : offset + n] = -sharpness * torch.eye(n)
        first.bias[:n] = 1.0


@dataclass
class Demonstrations:
    """Observations and the demonstrator's per-cutter targets for them."""

    obs: np.ndarray
    targets: np.ndarray

    def __len__(self) -> int:
        return len(self.obs)

    def extend(self, other: Demonstrations) -> Demonstrations:
        return Demonstrations(
            np.concatenate([self.obs, other.obs]), np.concatenate([self.targets, other.targets])
        )


class ActorPolicy:
    """A TD3 actor as a :mod:`tbmsim.evaluation` policy (deterministic, no noise); the env's
    cutter lives go through ``observe`` (an :class:`Observer`) first when given."""

    def __init__(
        self,
        actor_mu: nn.Sequential,
        name: str = "bc-td3",
        observe: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.actor_mu = actor_mu
        self.name = name
        self.observe = observe

    def reset(self) -> None:
        pass

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        if self.observe is not None:
            observation = self.observe(observation)
        with torch.inference_mode():
            obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)).unsqueeze(0)
            return self.actor_mu(obs)[0].numpy()


def _label(
    label: Callable[..., Plan], life: np.ndarray, previous: np.ndarray | None
) -> Plan:
    """The demonstrator's plan for one state; one that ``reads_previous`` (the rollout planner
    reading the ground) also gets the life one stroke before in the same episode (None at its
    first stroke), as the service gives the planner its stored previous stroke."""
    if getattr(label, "reads_previous", False):
        return label(life, previous=previous)
    return label(life)


def _run_batched(
    act: Callable[[np.ndarray], list[np.ndarray | Plan]] | None,
    config: SiteConfig,
    seeds: Sequence[int],
    label: Callable[..., Plan] | None = None,
    observe: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, list[np.ndarray], list[Plan]]:
    """Run one episode per seed in lockstep so the actor is called on a batch per stroke.

    ``act`` and ``label`` see the cutter lives; ``act`` None: the demonstrator's plans drive
    (each state is labelled once, which halves the cost of a demonstrator as slow as the
    planner). Returns the episode rewards and, when ``label`` is given, every observation
    (through ``observe`` when given) with the demonstrator's plan for it.
    """
    if act is None and label is None:
        raise ValueError("either act or label must be given")
    envs = [CutterChangingEnv(config=config) for _ in seeds]
    obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds, strict=True)])
    previous: list[np.ndarray | None] = [None] * len(envs)
    totals = np.zeros(len(envs))
    seen: list[np.ndarray] = []
    plans: list[Plan] = []
    for _ in range(config.strokes_per_episode):
        if label is not None:
            seen.append(obs.copy() if observe is None else observe(obs))
            labels = [_label(label, o, p) for o, p in zip(obs, previous, strict=True)]
            plans.extend(labels)
        decisions = labels if act is None else act(obs)
        previous = list(obs)
        nxt = []
        for k, (env, decision) in enumerate(zip(envs, decisions, strict=True)):
            if isinstance(decision, Plan):
                o, r, *_ = env.step_plan(decision)
            else:
                o, r, *_ = env.step(decision)
            totals[k] += r
            nxt.append(o)
        obs = np.stack(nxt)
    return totals, seen, plans


def _actor_act(
    actor_mu: nn.Sequential, observe: Callable[[np.ndarray], np.ndarray] | None = None
) -> Callable[[np.ndarray], list[np.ndarray]]:
    def act(obs: np.ndarray) -> list[np.ndarray]:
        if observe is not None:
            obs = observe(obs)
        with torch.inference_mode():
            return list(actor_mu(torch.as_tensor(obs, dtype=torch.float32)).numpy())

    return act


def collect(
    rule: Callable[..., Plan],
    config: SiteConfig,
    seeds: Sequence[int],
    actor_mu: nn.Sequential | None = None,
    observe: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[Demonstrations, np.ndarray]:
    """Label every state visited with the rule's plan; states come from the rule itself or,
    with ``actor_mu``, from the clone (DAgger). The rule reads the lives; the data (and the
    clone) hold them through ``observe`` when given; a rule that ``reads_previous`` also gets the
    life one stroke before. Returns the data and the episode rewards."""
    if hasattr(rule, "reset"):
        rule.reset()
    act = None if actor_mu is None else _actor_act(actor_mu, observe)
    totals, seen, plans = _run_batched(act, config, seeds, label=rule, observe=observe)
    n = config.n_cutters
    return Demonstrations(np.concatenate(seen), decision_targets(plans, n)), totals


def evaluate_actor(
    actor_mu: nn.Sequential,
    config: SiteConfig,
    seeds: Sequence[int],
    observe: Callable[[np.ndarray], np.ndarray] | None = None,
) -> float:
    """Mean episode reward of the deterministic actor on ``seeds`` (batched, for validation)."""
    totals, _, _ = _run_batched(_actor_act(actor_mu, observe), config, seeds)
    return float(totals.mean())


def fit(
    actor_mu: nn.Sequential,
    data: Demonstrations,
    steps: int,
    rng: np.random.Generator,
    *,
    batch_size: int = 512,
    learning_rate: float = 1e-3,
    acting_weight: float = 4.0,
    extra_columns: int = 128,
    acting_fraction: float = 0.25,
    optimizer: torch.optim.Optimizer | None = None,
) -> tuple[torch.optim.Optimizer, float]:
    """Minimise :func:`threshold_loss` for ``steps`` minibatches of the data; returns the
    optimiser (to continue with after more data arrives) and the mean loss of the last quarter.
    Acting states are drawn as ``acting_fraction`` of every minibatch: they are 5% of the
    strokes and hold nearly all the decisions, but drawing more of them teaches the clone to
    enter where the rule would not."""
    if optimizer is None:
        optimizer = torch.optim.Adam(actor_mu.parameters(), lr=learning_rate)
    n = data.targets.shape[1]
    obs = torch.as_tensor(data.obs, dtype=torch.float32)
    targets = torch.as_tensor(data.targets, dtype=torch.int64)
    acting_rows = np.flatnonzero((data.targets != LEAVE).any(axis=1))
    generator = torch.Generator().manual_seed(int(rng.integers(2**31)))
    running = []
    actor_mu.train()
    for _ in range(steps):
        idx = rng.integers(0, len(data), size=batch_size)
        boosted = int(batch_size * acting_fraction)
        if len(acting_rows) and boosted:
            idx[:boosted] = rng.choice(acting_rows, size=boosted)
        idx = torch.as_tensor(idx)
        columns = training_columns(targets[idx], n, extra_columns, generator)
        logits = column_logits(actor_mu, obs[idx], columns)
        loss = threshold_loss(logits, targets[idx], columns, acting_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running.append(loss.item())
    actor_mu.eval()
    tail = running[-max(1, len(running) // 4) :]
    return optimizer, float(np.mean(tail))


def sync_targets(model) -> None:
    """Make TD3's target networks equal to the online ones (after fitting the actor directly)."""
    model.actor_target.load_state_dict(model.actor.state_dict())
    model.critic_target.load_state_dict(model.critic.state_dict())


def snapshot(module: nn.Module) -> dict[str, torch.Tensor]:
    return copy.deepcopy(module.state_dict())
