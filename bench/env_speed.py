"""Steps per second of the environment, vectorised vs. a per-cutter loop, in the same run.

    python bench/env_speed.py [--steps 1000] [--rounds 15] [--out bench/results/env_speed.json]

Writes JSON with steps/s for random actions and for the no-op action, for both versions, and
their ratio (target: at least 10x). Actions are drawn before timing so only the stroke is timed;
the two versions alternate in rounds and the median ratio is reported.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from tbmsim import CutterChangingEnv, SiteConfig
from tbmsim.reference import LoopStroke


def make_env(steps: int, seed: int) -> CutterChangingEnv:
    env = CutterChangingEnv(config=SiteConfig(strokes_per_episode=steps))
    env.reset(seed=seed)
    return env


def time_block(step, actions: np.ndarray) -> float:
    start = time.perf_counter()
    for action in actions:
        step(action)
    return time.perf_counter() - start


def measure(actions: np.ndarray, loop_share: int, rounds: int) -> dict[str, float]:
    """Alternate short blocks of both versions so that load from other processes on a shared
    machine hits both alike; report the median of the per-round ratios."""
    vec_env = make_env(len(actions) * rounds, seed=1)
    loop_env = make_env(len(actions) * rounds, seed=1)
    loop = LoopStroke(loop_env.config, loop_env.geology)
    loop_actions = actions[: max(1, len(actions) // loop_share)]
    # One untimed stroke each first: the environment's compiled kernel is loaded (or compiled)
    # on its first call, which is start-up cost, not stroke cost.
    make_env(1, seed=0).step(actions[0])
    LoopStroke(loop_env.config, make_env(1, seed=0).geology).step(actions[0])
    vec_rates, loop_rates = [], []
    for _ in range(rounds):
        vec_rates.append(len(actions) / time_block(vec_env.step, actions))
        loop_rates.append(len(loop_actions) / time_block(loop.step, loop_actions))
    ratios = np.array(vec_rates) / np.array(loop_rates)
    return {
        "vectorised_steps_per_s": round(float(np.median(vec_rates)), 1),
        "loop_steps_per_s": round(float(np.median(loop_rates)), 1),
        "ratio_median": round(float(np.median(ratios)), 2),
        "ratio_min": round(float(ratios.min()), 2),
        "ratio_max": round(float(ratios.max()), 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="strokes per round")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument(
        "--loop-share", type=int, default=10, help="the loop version runs steps/N per round"
    )
    parser.add_argument("--out", default="bench/results/env_speed.json")
    args = parser.parse_args()
    n = SiteConfig().n_cutters
    rng = np.random.default_rng(0)
    random_actions = rng.uniform(-1, 1, (args.steps, n * n)).astype(np.float32)
    noop_actions = np.full((args.steps, n * n), -1.0, dtype=np.float32)
    results = {
        name: measure(actions, args.loop_share, args.rounds)
        for name, actions in (("random", random_actions), ("noop", noop_actions))
    }
    report = {
        "benchmark": "env_speed",
        "n_cutters": n,
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "loop_steps_per_round": args.steps // args.loop_share,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "target_ratio": 10,
        "results": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
