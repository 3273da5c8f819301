"""One-step policy improvement over the urgency rule by Monte Carlo rollouts.

At every stroke where the base rule would enter the cutterhead (some cutter at life 0) the
rollout policy lists a few candidate plans (the rule's own, renew only the cutters at 0, renew
also every cutter that mean wear would wear out within h strokes for several h, ...), scores each
by the mean return of the base rule continued for ``horizon`` strokes on ``futures`` sampled
geologies and carries out the best. Outside entry strokes it does what the rule does.

The futures are fresh geologies drawn with :func:`tbmsim.geology.generate_geology` from a
generator seeded by the policy's seed and the observation itself, never the episode's real
geology: the policy sees only the cutter lives, like the actor it may be cloned into, and the
same observation always gets the same plan. Every candidate is scored on the same futures
(common random numbers), so the comparison between candidates is far less noisy than each
value.

    python -m research.improve --episodes 30 --futures 16 --horizon 100 \
        --out research/results/improve.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tbmsim.actions import Plan, apply_plan
from tbmsim.candidates import Candidate, candidate_plans
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import (
    VALIDATION_SEED_BASE,
    EvaluationResult,
    Stat,
    evaluate,
    paired_difference,
    run_episode,
)
from tbmsim.geology import Geology, generate_geology
from tbmsim.policies import UrgencyRule, best_rule
from tbmsim.reward import bearing_failure, reward

__all__ = [
    "Candidate",
    "Futures",
    "OracleRolloutPolicy",
    "RolloutPolicy",
    "candidate_plans",
    "futures_from_geologies",
    "rollout_returns",
    "sample_futures",
]


@dataclass(frozen=True)
class Futures:
    """``K`` sampled futures of ``H`` strokes each, in the form a rollout consumes them.

    ``wear[k, s, i]``: life cutter ``i`` loses while boring stroke ``s`` of future ``k``;
    ``broken[k, s, i]``: the blocky event at the end of that stroke breaks cutter ``i``.
    """

    wear: np.ndarray
    broken: np.ndarray

    @property
    def count(self) -> int:
        return self.wear.shape[0]

    @property
    def horizon(self) -> int:
        return self.wear.shape[1]


def futures_from_geologies(config: SiteConfig, geologies: Sequence[Geology]) -> Futures:
    """The per-stroke wear and blocky breaks of geologies, as the environment computes them."""
    wear_per_rotation = config.rolling_distances / config.cutter_life
    horizon = min(len(g) for g in geologies)
    wear = np.empty((len(geologies), horizon, config.n_cutters))
    broken = np.zeros((len(geologies), horizon, config.n_cutters), dtype=bool)
    for k, g in enumerate(geologies):
        # The same product as CutterChangingEnv.reset, so a rollout wears cutters as an episode.
        rotations = config.stroke_length / (g.penetration[:horizon] / 1000.0)
        wear[k] = rotations[:, None] * wear_per_rotation[None, :]
        for s in range(horizon):
            broken[k, s, g.blocky_broken[s]] = True
    return Futures(wear, broken)


def sample_futures(
    config: SiteConfig, rng: np.random.Generator, count: int, horizon: int
) -> Futures:
    """``count`` fresh geologies of ``horizon`` strokes drawn from ``rng`` (walks start anew: the
    policy does not know the ground it is in, only the cutter lives)."""
    short = config.with_overrides(strokes_per_episode=horizon)
    return futures_from_geologies(config, [generate_geology(short, rng) for _ in range(count)])


def rollout_returns(
    life: np.ndarray,
    first_plan: Plan,
    futures: Futures,
    base_rule: UrgencyRule,
    config: SiteConfig,
    terminal_price: float = 0.0,
) -> np.ndarray:
    """Return of carrying out ``first_plan`` now and the base rule afterwards, per future.

    Stroke 0 of every future is the current stroke: the plan is rewarded on the state after it
    (as the environment does), then the stroke is bored. The base rule must enter only when a
    cutter is at 0 (the urgency rule does): every other stroke then scores exactly 1 (all
    cutters good, nothing done), so the rule is called only on the few entry strokes and the K
    futures advance together in numpy.

    ``terminal_price`` credits the life left after the last stroke at that many times each
    cutter's replacement penalty (alpha * w_i / C_w): without it a plan that renews more looks
    worse than it is, since the rollout sees the cost of renewing but not all the life bought.
    """
    count, horizon, n = futures.wear.shape
    state = np.repeat(np.asarray(life, dtype=np.float64)[None, :], count, axis=0)
    totals = np.zeros(count)
    paper_check = config.bearing_check_mode == "paper"
    wear, broken = futures.wear, futures.broken
    for s in range(horizon):
        at_zero = (state <= 0.0).any(axis=1)
        acting = range(count) if s == 0 else at_zero.nonzero()[0].tolist()
        totals += 1.0
        for k in acting:
            plan = first_plan if s == 0 else base_rule(state[k])
            outcome = apply_plan(state[k], plan)
            # Same bearing check as CutterChangingEnv._finish_stroke; stroke 0 of a rollout has
            # no previous blocky event it knows of (every candidate renews the cutters at 0).
            if paper_check:
                hit = broken[k, s - 1].nonzero()[0] if s > 0 else ()
            else:
                hit = broken[k, s].nonzero()[0]
            failed = len(hit) > 0 and bearing_failure(outcome.state, hit)
            totals[k] += (
                reward(outcome.state, outcome.replaced, outcome.moved, failed, config) - 1.0
            )
            state[k] = outcome.state
        state -= wear[:, s]
        np.maximum(state, 0.0, out=state)
        state[broken[:, s]] = 0.0
    if terminal_price:
        price = terminal_price * config.alpha * config.cutter_weights / config.cutter_weight_sum
        totals += state @ price
    return totals


@dataclass
class RolloutStats:
    """What the policy chose at the entries it decided (for the report)."""

    decisions: int = 0
    overruled: int = 0
    chosen: Counter = field(default_factory=Counter)
    seconds: float = 0.0


class RolloutPolicy:
    """The base rule, improved by one step of policy iteration at its entry strokes.

    ``futures`` sampled geologies of ``horizon`` strokes score every candidate; the best mean
    return wins, but a candidate replaces the rule's own plan only when its mean advantage over
    it exceeds ``margin_se`` standard errors of the paired differences (0: any advantage), so
    that noise alone does not overrule the rule.
    """

    def __init__(
        self,
        base_rule: UrgencyRule,
        config: SiteConfig,
        *,
        futures: int = 16,
        horizon: int = 100,
        seed: int = 0,
        terminal_price: float = 0.0,
        margin_se: float = 0.0,
        horizons: Sequence[float] = (10, 25, 50, 100, 200),
        span_horizons: Sequence[float] = (100, 300),
        life_levels: Sequence[float] = (0.3, 0.5),
    ) -> None:
        if futures < 1 or horizon < 1:
            raise ValueError("futures and horizon must be at least 1")
        self.base_rule = base_rule
        self.config = config
        self.futures = futures
        self.horizon = horizon
        self.seed = seed
        self.terminal_price = terminal_price
        self.margin_se = margin_se
        self.horizons = tuple(horizons)
        self.span_horizons = tuple(span_horizons)
        self.life_levels = tuple(life_levels)
        self.wear = np.asarray(base_rule.wear, dtype=np.float64)
        self.stats = RolloutStats()

    @property
    def name(self) -> str:
        return (
            f"rollout({self.base_rule.name}, K={self.futures}, H={self.horizon}, "
            f"terminal_price={self.terminal_price:g}, margin_se={self.margin_se:g})"
        )

    def reset(self) -> None:
        pass

    def _rng(self, life: np.ndarray) -> np.random.Generator:
        # Seeded by the observation: a pure function of what the policy sees, so DAgger labels
        # of the same state agree and a rerun gives the same episode.
        digest = hashlib.blake2b(np.asarray(life, dtype=np.float32).tobytes(), digest_size=8)
        return np.random.default_rng([self.seed, int.from_bytes(digest.digest(), "little")])

    def _futures(self, life: np.ndarray) -> Futures:
        return sample_futures(self.config, self._rng(life), self.futures, self.horizon)

    def values(self, life: np.ndarray) -> tuple[list[Candidate], np.ndarray]:
        """Every candidate of an entry state and its returns on the shared futures, (C, K)."""
        life = np.asarray(life, dtype=np.float64)
        candidates = candidate_plans(
            life,
            self.base_rule(life),
            self.wear,
            self.horizons,
            self.span_horizons,
            self.life_levels,
        )
        futures = self._futures(life)
        returns = np.stack(
            [
                rollout_returns(
                    life, c.plan, futures, self.base_rule, self.config, self.terminal_price
                )
                for c in candidates
            ]
        )
        return candidates, returns

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        if life.min() > 0.0:
            return self.base_rule(life)
        start = time.perf_counter()
        candidates, returns = self.values(life)
        advantage = returns - returns[0]
        mean = advantage.mean(axis=1)
        if self.futures > 1:
            se = advantage.std(axis=1, ddof=1) / np.sqrt(self.futures)
        else:
            se = np.zeros(len(candidates))
        eligible = mean > self.margin_se * se
        eligible[0] = True
        best = int(np.argmax(np.where(eligible, mean, -np.inf)))
        self.stats.decisions += 1
        self.stats.overruled += best != 0
        self.stats.chosen[candidates[best].name] += 1
        self.stats.seconds += time.perf_counter() - start
        return candidates[best].plan


class OracleRolloutPolicy(RolloutPolicy):
    """A diagnostic, not a policy one could deploy: the rollout runs on the episode's real
    future (geology and blocky events of ``env`` from its current stroke, cut at the episode's
    end), one future per candidate. It bounds what better foresight could buy over the rule."""

    def __init__(self, base_rule: UrgencyRule, config: SiteConfig, env, **kwargs) -> None:
        super().__init__(base_rule, config, futures=1, **kwargs)
        self.env = env

    @property
    def name(self) -> str:
        return f"oracle-rollout({self.base_rule.name}, H={self.horizon})"

    def _futures(self, life: np.ndarray) -> Futures:
        env = self.env
        s = env.stroke
        end = min(s + self.horizon, len(env.geology))
        broken = np.zeros((1, end - s, self.config.n_cutters), dtype=bool)
        for t, cutters in enumerate(env._blocky_broken[s:end]):
            broken[0, t, cutters] = True
        return Futures(env._wear[None, s:end].copy(), broken)


def _summary(result) -> dict:
    return {
        "policy": result.policy,
        "mean": result.reward.mean,
        "std": result.reward.std,
        "entries": result.entries_stat.mean,
        "replaced_per_stroke": result.replaced.mean,
        "bearing_failures": result.bearing_failures_stat.mean,
    }


def _evaluate_on(policy, env: CutterChangingEnv, seeds: list[int]) -> EvaluationResult:
    """:func:`tbmsim.evaluation.evaluate` on a given env (the oracle must read its future)."""
    records = [run_episode(policy, env, s) for s in seeds]
    n_s = env.config.strokes_per_episode
    per = {
        "episode_reward": [r.total_reward for r in records],
        "replaced_per_stroke": [sum(map(len, r.replaced)) / n_s for r in records],
        "moved_per_stroke": [sum(map(len, r.moved)) / n_s for r in records],
        "broken_per_stroke": [float(r.broken_after_action.mean()) for r in records],
        "entries": [r.entries for r in records],
        "bearing_failures": [r.bearing_failures for r in records],
    }
    stats = {
        "reward": "episode_reward",
        "replaced": "replaced_per_stroke",
        "moved": "moved_per_stroke",
        "broken": "broken_per_stroke",
        "entries_stat": "entries",
        "bearing_failures_stat": "bearing_failures",
    }
    return EvaluationResult(
        policy=policy.name,
        seeds=list(seeds),
        n_strokes=n_s,
        **per,
        **{name: Stat.of(per[key]) for name, key in stats.items()},
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=30, help="validation episodes")
    p.add_argument("--futures", type=int, default=16, help="sampled futures per entry (K)")
    p.add_argument("--horizon", type=int, default=100, help="strokes per rollout (H)")
    p.add_argument("--terminal-price", type=float, default=0.0)
    p.add_argument("--margin-se", type=float, default=0.0)
    p.add_argument("--horizons", type=float, nargs="*", default=[10, 25, 50, 100, 200])
    p.add_argument("--span-horizons", type=float, nargs="*", default=[100, 300])
    p.add_argument("--life-levels", type=float, nargs="*", default=[0.3, 0.5])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--oracle",
        action="store_true",
        help="diagnostic: roll out on the episode's real future (OracleRolloutPolicy)",
    )
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.episodes < 2:
        p.error("--episodes must be at least 2 (a paired interval needs two)")
    config = SiteConfig()
    rule = best_rule()
    shared = {
        "horizon": args.horizon,
        "seed": args.seed,
        "terminal_price": args.terminal_price,
        "margin_se": args.margin_se,
        "horizons": args.horizons,
        "span_horizons": args.span_horizons,
        "life_levels": args.life_levels,
    }
    base = evaluate(rule, config, episodes=args.episodes, seed=VALIDATION_SEED_BASE)
    start = time.perf_counter()
    if args.oracle:
        env = CutterChangingEnv(config=config)
        policy = OracleRolloutPolicy(rule, config, env, **shared)
        improved = _evaluate_on(policy, env, base.seeds)
    else:
        policy = RolloutPolicy(rule, config, futures=args.futures, **shared)
        improved = evaluate(policy, config, episodes=args.episodes, seed=VALIDATION_SEED_BASE)
    wall = time.perf_counter() - start
    report = {
        "command": [
            "python",
            "-m",
            "research.improve",
            *(argv if argv is not None else sys.argv[1:]),
        ],
        "validation_seeds": [VALIDATION_SEED_BASE, args.episodes],
        "rule": _summary(base),
        "rollout": _summary(improved),
        "rollout_minus_rule": paired_difference(improved, base),
        "seconds_per_episode": wall / args.episodes,
        "entries_decided": policy.stats.decisions,
        "rule_overruled": policy.stats.overruled,
        "chosen": dict(policy.stats.chosen.most_common()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
