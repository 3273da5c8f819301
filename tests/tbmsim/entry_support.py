"""Entry states (a cutter at 0) of real episodes, for the planner's and the rollouts' tests."""

from __future__ import annotations

import numpy as np

from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv


def entry_states(config: SiteConfig, rule, count: int, seed: int) -> list[np.ndarray]:
    """The first ``count`` states with a cutter at 0 of episodes from ``seed`` on, ``rule``
    playing them (the next seed's episode when one ends)."""
    env = CutterChangingEnv(config=config)
    life, _ = env.reset(seed=seed)
    states = []
    while len(states) < count:
        if life.min() <= 0:
            states.append(np.asarray(life, dtype=np.float64).copy())
        life, _, terminated, truncated, _ = env.step_plan(rule(life))
        if terminated or truncated:
            seed += 1
            life, _ = env.reset(seed=seed)
    return states
