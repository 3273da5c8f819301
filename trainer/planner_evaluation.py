"""``trainer evaluate-planner``: the rollout planner of ``POST /recommend`` with a model, on
held-out episodes of the model's site.

The service's ``"planner": "rollout"`` answers an entry state (some cutter at 0) with the
rollout planner's plan and every other state with the model's (``tbmsim.planner.PlannerPolicy``
plays exactly that). A recommender worse than the rule is worse than nothing, so the planner is
measured per model as the model is: on the same seeds, the model's best rule, the model alone
and the planner policy, paired per seed. ``--write`` stores the result as the model folder's
``planner_evaluation.json`` (:class:`tbmsim.checkpoint.PlannerEvaluation`), which the service
reports with every planned answer and by which it advises the rule's plan at entries where the
planner lost to the rule.

The planner is the service's: the urgency rule the model is compared with (the best of its
manifest's ``site_rules``, else the best rule for its site) and ``tbmsim.planner``'s defaults.
``play_seeds`` is shared with ``bench/planner.py compare``, which varies the settings.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from tbmsim.checkpoint import (
    Checkpoint,
    PairedDifference,
    PlannerEvaluation,
    load_checkpoint,
    write_planner_evaluation,
)
from tbmsim.checkpoint.summary import PlannerDecisionTimes
from tbmsim.config import site_digest
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE, run_episode
from tbmsim.planner import PlannerPolicy, RolloutPlanner
from tbmsim.policies import UrgencyRule, best_rule
from trainer.training import TrainerError

__all__ = [
    "evaluate_planner",
    "planner_rule",
    "planner_table",
    "play_seeds",
    "store_planner_evaluation",
]

KINDS = ("rule", "model", "planner")


def planner_rule(checkpoint: Checkpoint) -> Any:
    """The rule the service compares the model with and its planner continues with: the best
    of the manifest's ``site_rules``, else the best rule for the model's site (what the service
    uses without ``TBM_RULE_SETTINGS``)."""
    tuned = checkpoint.baseline_rule
    return tuned if tuned is not None else best_rule(config=checkpoint.site_config)


def _with_critic(settings: dict, checkpoint: Checkpoint) -> dict:
    """The planner's settings with the model's candidate critic to continue its rollouts with,
    where they ask for one (``critic_entries``)."""
    if not settings.get("critic_entries"):
        return settings
    return {**settings, "critic": checkpoint.feature_critic}


def build_planner(checkpoint: Checkpoint, settings: dict) -> RolloutPlanner:
    """The rollout planner over the model's site and rule, with ``settings`` (keyword arguments
    of :class:`RolloutPlanner`; empty: the service's defaults)."""
    rule = planner_rule(checkpoint)
    if not isinstance(rule, UrgencyRule):
        raise TrainerError(
            f"the rollout planner continues with the urgency rule; model "
            f"{checkpoint.model_id}'s baseline rule is {rule.name}"
        )
    return RolloutPlanner(rule, checkpoint.site_config, **_with_critic(settings, checkpoint))


_WORKER: dict = {}


def _init_worker(folder: str, settings: dict, offer_model: bool, drive_end: bool = False) -> None:
    import torch

    torch.set_num_threads(1)
    checkpoint = load_checkpoint(folder)
    _WORKER.update(
        checkpoint=checkpoint,
        rule=planner_rule(checkpoint),
        planner=build_planner(checkpoint, settings),
        env=CutterChangingEnv(config=checkpoint.site_config),
        offer_model=offer_model,
        drive_end=drive_end,
    )


def _episode_figures(record) -> dict:
    return {
        "reward": record.total_reward,
        "entries": record.entries,
        "replaced": int(sum(map(len, record.replaced))),
        "bearing_failures": int(record.bearing_failures),
    }


def _play_seed(seed: int) -> dict:
    from trainer.evaluate import CheckpointPolicy

    w = _WORKER
    env = w["env"]
    rule = run_episode(w["rule"], env, seed)
    model = run_episode(CheckpointPolicy(w["checkpoint"]), env, seed)
    policy = PlannerPolicy(
        w["planner"],
        CheckpointPolicy(w["checkpoint"]),
        offer_elsewhere=w["offer_model"],
        drive_end=w["drive_end"],
    )
    start = time.perf_counter()
    planned = run_episode(policy, env, seed)
    wall = time.perf_counter() - start
    return {
        "seed": seed,
        "rule": _episode_figures(rule),
        "model": _episode_figures(model),
        "planner": {
            **_episode_figures(planned),
            "decisions": policy.decisions,
            "overruled": policy.overruled,
            "decision_seconds": policy.seconds,
            "episode_seconds": wall,
        },
    }


def play_seeds(
    folder: str | Path,
    seeds: Iterable[int],
    settings: dict | None = None,
    workers: int = 1,
    offer_model: bool = False,
    on_row: Callable[[dict], None] | None = None,
    drive_end: bool = False,
) -> list[dict]:
    """Each seed's episode played by the rule, the model and the planner policy, in seed order,
    with ``workers`` processes (1: in this process). Per seed: each one's reward, entries,
    cutters replaced and bearing failures, and the planner's decisions, overrules and seconds
    per decision. ``drive_end``: the planner is told the strokes left to the episode's end
    (``tbmsim.planner.PlannerPolicy``), as a request's ``strokes_left`` tells the service's."""
    settings = dict(settings or {})
    seeds = list(seeds)
    rows = []
    if workers <= 1:
        _init_worker(str(folder), settings, offer_model, drive_end)
        for seed in seeds:
            rows.append(_play_seed(seed))
            if on_row is not None:
                on_row(rows[-1])
        return rows
    context = multiprocessing.get_context("spawn")
    with context.Pool(
        workers,
        initializer=_init_worker,
        initargs=(str(folder), settings, offer_model, drive_end),
    ) as pool:
        for row in pool.imap(_play_seed, seeds):
            rows.append(row)
            if on_row is not None:
                on_row(row)
    return rows


def evaluate_planner(
    checkpoint: Checkpoint,
    episodes: int = 100,
    seed: int = TEST_SEED_BASE,
    workers: int = 1,
    command: Sequence[str] = (),
    on_row: Callable[[dict], None] | None = None,
) -> PlannerEvaluation:
    """The service's planner with ``checkpoint`` on seeds ``seed .. seed+episodes-1``."""
    if episodes < 2:
        raise TrainerError(f"--episodes: at least 2 for a paired interval, got {episodes}")
    planner = build_planner(checkpoint, {})
    rows = play_seeds(checkpoint.path, range(seed, seed + episodes), {}, workers, on_row=on_row)
    reward = {k: np.array([r[k]["reward"] for r in rows]) for k in KINDS}
    seconds = np.concatenate([r["planner"]["decision_seconds"] for r in rows])
    rule = planner.rule.name
    model_name = f"{checkpoint.model_id} ({checkpoint.algorithm})"
    return PlannerEvaluation(
        model_id=checkpoint.model_id,
        weights_sha256=checkpoint.manifest.weights_sha256,
        site_sha256=site_digest(checkpoint.site_config),
        seed=seed,
        episodes=episodes,
        strokes_per_episode=checkpoint.site_config.strokes_per_episode,
        evaluated_at=datetime.now(UTC).replace(microsecond=0),
        planner=planner.describe(),
        best_rule=rule,
        mean_reward={k: float(v.mean()) for k, v in reward.items()},
        entries_per_episode={k: float(np.mean([r[k]["entries"] for r in rows])) for k in KINDS},
        replaced_per_episode={k: float(np.mean([r[k]["replaced"] for r in rows])) for k in KINDS},
        planner_minus_rule=PairedDifference.of(reward["planner"] - reward["rule"], rule),
        planner_minus_model=PairedDifference.of(reward["planner"] - reward["model"], model_name),
        model_minus_rule=PairedDifference.of(reward["model"] - reward["rule"], rule),
        decisions=int(sum(r["planner"]["decisions"] for r in rows)),
        overruled=int(sum(r["planner"]["overruled"] for r in rows)),
        decision_seconds=None if len(seconds) == 0 else PlannerDecisionTimes(
            p50=float(np.percentile(seconds, 50)),
            p99=float(np.percentile(seconds, 99)),
            max=float(seconds.max()),
        ),
        command=list(command),
    )


def store_planner_evaluation(checkpoint: Checkpoint, evaluation: PlannerEvaluation) -> Path:
    """Write ``evaluation`` into the model's folder; refuses one made for another model."""
    if (
        evaluation.model_id != checkpoint.model_id
        or evaluation.weights_sha256 != checkpoint.manifest.weights_sha256
    ):
        raise TrainerError(
            f"the planner evaluation is of model {evaluation.model_id}, not of "
            f"{checkpoint.model_id} at {checkpoint.path}"
        )
    return write_planner_evaluation(checkpoint.path, evaluation)


def _interval(p: PairedDifference) -> str:
    if p.ci95_low is None or p.ci95_high is None:
        return f"{p.mean:+.3f}"
    return f"{p.mean:+.3f} [{p.ci95_low:+.3f}, {p.ci95_high:+.3f}]"


def planner_table(evaluation: PlannerEvaluation) -> str:
    """The evaluation as a short markdown table, as the command prints it."""
    e = evaluation
    times = e.decision_seconds
    timing = (
        "no entry decided"
        if times is None
        else f"p50 {times.p50 * 1000:.0f} ms, p99 {times.p99 * 1000:.0f} ms"
    )
    return "\n".join([
        f"rollout planner with {e.model_id} on {e.episodes} held-out episodes "
        f"(seeds {e.seed}..{e.seed + e.episodes - 1}), paired per seed:",
        "",
        "| policy | mean reward | entries / episode | cutters replaced / episode |",
        "|---|---|---|---|",
        *(
            f"| {label} | {e.mean_reward[k]:.2f} | {e.entries_per_episode[k]:.1f} | "
            f"{e.replaced_per_episode[k]:.1f} |"
            for k, label in (
                ("planner", f"rollout planner, `{e.model_id}` elsewhere"),
                ("model", f"model `{e.model_id}`"),
                ("rule", f"best rule `{e.best_rule}`"),
            )
        ),
        "",
        "| paired, per episode | mean [95% CI] |",
        "|---|---|",
        f"| planner - best rule | {_interval(e.planner_minus_rule)} |",
        f"| planner - model | {_interval(e.planner_minus_model)} |",
        f"| model - best rule | {_interval(e.model_minus_rule)} |",
        "",
        f"entries decided {e.decisions}, overruled the rule at {e.overruled}; time per "
        f"decision {timing}",
    ])
