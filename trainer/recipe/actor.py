"""Stage 3 of the site recipe: distil the critic's policy into a TD3 actor (BC + DAgger).

The actor keeps the paper's flat ``n*n`` encoding and observes four history-free blocks that the
service rebuilds from a request and the manifest alone: the cutter lives, where the rule acts
(``rule_plan``), strokes left at mean wear, and where the critic's policy acts
(``critic_plan``). Seeing the critic's choice, the actor learns to copy it: on the default site
its held-out score equals the critic policy's to 0.001 (docs/agent.md, section 7.4). No TD3
gradient step is taken on the actor; stage 4 trains the TD3 critic for it.

With the preset's ``teacher: planner`` the labels at entry states are the rollout planner's
(:class:`PlannerTeacher`, issue 19 item 3: distil the planner into the actor) while the
observation stays the same four blocks, so the model serves as any recipe model does.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from tbmsim.actions import Plan
from tbmsim.candidates import CriticRule
from tbmsim.checkpoint import FeatureObservation, Observer
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.planner import RolloutPlanner
from tbmsim.policies import UrgencyRule
from trainer.agents import build_agent
from trainer.imitation import (
    Demonstrations,
    collect,
    evaluate_actor,
    fit,
    init_zero_detectors,
    snapshot,
)
from trainer.presets import build_preset
from trainer.recipe.preset import RecipePreset

__all__ = [
    "ACTOR_FEATURES",
    "ActorRun",
    "PlannerTeacher",
    "agent_preset",
    "collect_parallel",
    "distil",
    "make_agent",
    "recipe_observer",
    "teacher_for",
]

ACTOR_FEATURES: tuple[str, ...] = ("cutter_life", "rule_plan", "strokes_left", "critic_plan")


def recipe_observer(config: SiteConfig, rule: UrgencyRule, critic: CriticRule) -> Observer:
    """The actor's observation, built by the one :class:`~tbmsim.checkpoint.Observer` the
    service's ``Checkpoint.observe`` uses (the rule's plan computed once per state)."""
    return Observer(config, ACTOR_FEATURES, rule=rule, critic=critic)


class PlannerTeacher:
    """The rollout planner as the actor's demonstrator: its plan at entry states (a cutter at
    0), the critic's policy elsewhere (which there is the rule's plan: no entry).

    It is asked with the life one stroke before in the same episode (``reads_previous``), from
    whose wear the planner reads the ground being bored, as ``tbmsim.planner.PlannerPolicy`` and
    the service give it; the actor itself observes the state alone, so what it can learn of
    the planner is the part the state shows."""

    reads_previous = True

    def __init__(self, planner: RolloutPlanner, elsewhere: Callable[[np.ndarray], Plan]) -> None:
        self.planner = planner
        self.elsewhere = elsewhere

    @property
    def name(self) -> str:
        return self.planner.name

    def reset(self) -> None:
        pass

    def __call__(self, life: np.ndarray, previous: np.ndarray | None = None) -> Plan:
        decision = self.planner.decide(life, previous=previous)
        return self.elsewhere(life) if decision is None else decision.plan


def teacher_for(
    preset: RecipePreset, config: SiteConfig, rule: UrgencyRule, critic: CriticRule
) -> CriticRule | PlannerTeacher:
    """The actor's demonstrator that ``preset.teacher`` names: the critic's policy, or the
    rollout planner over the site's tuned urgency rule with the service's settings (those of
    ``tbmsim.planner``) but ``planner_futures`` futures and ``planner_ground`` (off: futures
    in unknown ground, the part of the planner the actor's history-free observation shows), and
    without the span narrowing (``narrow_span``), which came after the distillation runs of
    docs/results.md: their commands remake what they measured."""
    if preset.teacher == "critic":
        return critic
    planner = RolloutPlanner(
        rule,
        config,
        futures=preset.planner_futures,
        ground=preset.planner_ground,
        narrow_span=False,
    )
    return PlannerTeacher(planner, critic)


def agent_preset(preset: RecipePreset) -> dict:
    """The ``trainer.presets.Preset`` of the SB3 TD3 agent that carries the actor and critic.

    ReLU hidden units: the decisions are sharp thresholds on the lives (a cutter at exactly 0),
    which piecewise-linear units represent with few neurons."""
    teacher = "candidate critic's policy" if preset.teacher == "critic" else "rollout planner"
    return {
        "algorithm": "TD3",
        "description": f"the site recipe's TD3 agent: actor distilled from the {teacher} "
        "(BC + DAgger), critic trained for that actor (policy evaluation)",
        "net_arch": list(preset.net_arch),
        "critic_arch": list(preset.net_arch),
        "activation": "relu",
        "learning_rate": preset.value_learning_rate,
        "gamma": preset.gamma,
        "action_noise": "none",
        "buffer_size": 50_000,
        "batch_size": preset.value_batch_size,
        "learning_starts": 0,
        "tau": preset.value_tau,
        "train_freq": 1,
        "gradient_steps": 1,
        "policy_delay": 2,
        "target_policy_noise": 0.0,
        "target_noise_clip": 0.0,
    }


def make_agent(config: SiteConfig, preset: RecipePreset, observer: Observer, seed: int):
    """The SB3 TD3 agent on the observed env, built as ``rebuild_sb3_model`` rebuilds it."""
    env = FeatureObservation(CutterChangingEnv(config=config), observer)
    return build_agent(build_preset(agent_preset(preset)), env, seed)


# Set in the parent before the labelling processes fork (inherited, never pickled).
_SHARED: dict = {}


def _collect_share(seeds: list[int]) -> tuple[Demonstrations, np.ndarray]:
    return collect(
        _SHARED["expert"],
        _SHARED["config"],
        seeds,
        actor_mu=_SHARED["actor_mu"],
        observe=_SHARED["observe"],
    )


def collect_parallel(
    expert: Callable[..., Plan],
    config: SiteConfig,
    seeds: Sequence[int],
    observe: Callable[[np.ndarray], np.ndarray],
    actor_mu=None,
    workers: int = 1,
) -> tuple[Demonstrations, np.ndarray]:
    """:func:`trainer.imitation.collect` split over ``workers`` forked processes, in seed
    order (the labels do not depend on the split: the expert reads the state alone, or with the
    planner the state and the stroke before in the same episode)."""
    _SHARED.update(expert=expert, config=config, observe=observe, actor_mu=actor_mu)
    shares = [list(part) for part in np.array_split(np.asarray(seeds), workers) if len(part)]
    if workers <= 1 or len(shares) == 1:
        return _collect_share(list(seeds))
    with multiprocessing.get_context("fork").Pool(len(shares)) as pool:
        results = pool.map(_collect_share, shares)
    data = results[0][0]
    for more, _ in results[1:]:
        data = data.extend(more)
    return data, np.concatenate([totals for _, totals in results])


@dataclass
class ActorRun:
    """What the distillation did: the validation curve and the best round."""

    curve: list[dict] = field(default_factory=list)
    best_validation: float = float("-inf")
    best_round: int = 0
    labelled_states: int = 0
    strokes: int = 0


def distil(
    model,
    expert: CriticRule | PlannerTeacher,
    observer: Observer,
    config: SiteConfig,
    preset: RecipePreset,
    *,
    seed: int,
    first_seed: int,
    validation_seeds: Sequence[int],
    rule_validation: float,
    on_round: Callable[[dict], None] | None = None,
    stop: Callable[[], bool] | None = None,
    elapsed: Callable[[], float] | None = None,
    warm: bool = False,
    extra: Demonstrations | None = None,
) -> ActorRun:
    """Behaviour cloning on ``demo_episodes`` expert-driven episodes (``expert``: the critic's
    policy or the planner, :func:`teacher_for`), then ``dagger_rounds``
    rounds on episodes the actor drives; the actor of the best validation round is left in
    ``model``. ``stop`` returning True ends the rounds early (the best so far is kept);
    ``elapsed``: the run's wall time so far, recorded with each round (the learning curve).
    ``warm``: the actor already holds trained weights (``trainer retrain``'s parent), which
    are kept as the start instead of the zero detectors, and are the best so far until a round
    validates higher. ``extra``: more demonstrations (the site's operators' plans) kept in the
    data of every round."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    actor_mu = model.actor.mu
    if warm:
        start_state = snapshot(actor_mu)
        start_validation = evaluate_actor(actor_mu, config, validation_seeds, observer)
    else:
        init_zero_detectors(actor_mu, config.n_cutters, offset=0)
    run = ActorRun()
    n_s = config.strokes_per_episode
    next_seed = first_seed
    fit_kwargs = {
        "batch_size": preset.batch_size,
        "acting_weight": preset.acting_weight,
        "acting_fraction": preset.acting_fraction,
    }

    def record(phase: str, loss: float, driven: float) -> float:
        value = evaluate_actor(actor_mu, config, validation_seeds, observer)
        run.curve.append(
            {
                "phase": phase,
                "round": len(run.curve),
                "strokes": run.strokes,
                "validation": value,
                "validation_minus_rule": value - rule_validation,
                "episodes_driven_reward": driven,
                "loss": loss,
                "run_seconds": None if elapsed is None else elapsed(),
            }
        )
        if on_round is not None:
            on_round(run.curve[-1])
        return value

    seeds = list(range(next_seed, next_seed + preset.demo_episodes))
    next_seed += preset.demo_episodes
    data, totals = collect_parallel(expert, config, seeds, observer, workers=preset.workers)
    if extra is not None:
        data = data.extend(extra)
    run.strokes += len(seeds) * n_s
    optimizer, loss = fit(
        actor_mu,
        data,
        2 * preset.grad_steps,
        rng,
        learning_rate=preset.learning_rate,
        **fit_kwargs,
    )
    run.best_validation = record("bc", loss, float(totals.mean()))
    best_state = snapshot(actor_mu)
    if warm and start_validation > run.best_validation:
        # The parent's actor validated higher than its refit: it stays the one to beat.
        run.best_validation, run.best_round, best_state = start_validation, -1, start_state
    for round_index in range(preset.dagger_rounds):
        if stop is not None and stop():
            break
        seeds = list(range(next_seed, next_seed + preset.dagger_episodes))
        next_seed += preset.dagger_episodes
        fresh, totals = collect_parallel(
            expert, config, seeds, observer, actor_mu=actor_mu, workers=preset.workers
        )
        run.strokes += len(seeds) * n_s
        data = data.extend(fresh)
        # Smaller steps as the data settles: the last errors are near the thresholds.
        for group in optimizer.param_groups:
            group["lr"] = preset.learning_rate * max(
                0.1, 1.0 - (round_index + 1) / preset.dagger_rounds
            )
        optimizer, loss = fit(
            actor_mu, data, preset.grad_steps, rng, optimizer=optimizer, **fit_kwargs
        )
        value = record("dagger", loss, float(totals.mean()))
        if value > run.best_validation:
            run.best_validation, run.best_round, best_state = (
                value,
                round_index + 1,
                snapshot(actor_mu),
            )
    actor_mu.load_state_dict(best_state)
    model.actor_target.load_state_dict(model.actor.state_dict())
    run.labelled_states = len(data)
    return run
