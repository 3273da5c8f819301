"""Steps per second of the environment, vectorised vs. a per-cutter loop, in the same run.

    python bench/env_speed.py [--steps 5000] [--out bench/results/env_speed.json]

Writes JSON with steps/s for random actions and for the no-op action, for both versions, and
the ratio (target: at least 10x). Actions are drawn before timing so only the stroke is timed.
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


def time_vectorised(actions: np.ndarray, seed: int) -> float:
    env = CutterChangingEnv(config=SiteConfig(strokes_per_episode=len(actions)))
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    return len(actions) / (time.perf_counter() - start)


def time_loop(actions: np.ndarray, seed: int) -> float:
    env = CutterChangingEnv(config=SiteConfig(strokes_per_episode=len(actions)))
    env.reset(seed=seed)
    stroke = LoopStroke(env.config, env.geology)
    start = time.perf_counter()
    for action in actions:
        stroke.step(action)
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--loop-steps", type=int, default=500, help="the loop version is slow")
    parser.add_argument("--out", default="bench/results/env_speed.json")
    args = parser.parse_args()
    n = SiteConfig().n_cutters
    rng = np.random.default_rng(0)
    random_actions = rng.uniform(-1, 1, (args.steps, n * n)).astype(np.float32)
    noop_actions = np.full((args.steps, n * n), -1.0, dtype=np.float32)
    results = {}
    for name, actions in (("random", random_actions), ("noop", noop_actions)):
        vec = time_vectorised(actions, seed=1)
        loop = time_loop(actions[: args.loop_steps], seed=1)
        results[name] = {
            "vectorised_steps_per_s": round(vec, 1),
            "loop_steps_per_s": round(loop, 1),
            "ratio": round(vec / loop, 2),
        }
    report = {
        "benchmark": "env_speed",
        "n_cutters": n,
        "steps": args.steps,
        "loop_steps": args.loop_steps,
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
