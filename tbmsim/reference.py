"""A straightforward per-cutter loop version of one stroke, written the way the published code
does it. Used as the baseline of ``bench/env_speed.py`` and as an independent cross-check of the
vectorised environment in the tests; never used for training."""

from __future__ import annotations

import math

import numpy as np

from tbmsim.config import SiteConfig
from tbmsim.geology import Geology


class LoopStroke:
    """Applies one stroke to plain Python lists, cutter by cutter."""

    def __init__(self, config: SiteConfig, geology: Geology) -> None:
        self.config = config
        self.geology = geology
        self.n = config.n_cutters
        self.state = [1.0] * self.n
        self.stroke = 0

    def step(self, action: np.ndarray) -> float:
        n, c = self.n, self.config
        state = self.state
        replaced, inward, wrong = [], [], []
        for i in range(n - 1, -1, -1):
            row = action[i * n : i * n + n]
            best_j, best_v = 0, row[0]
            for j in range(1, n):
                if row[j] > best_v:
                    best_j, best_v = j, row[j]
            if best_v < row.dtype.type(0.9):
                continue
            if best_j == i:
                state[i] = 1.0
                replaced.append(i)
            elif best_j < i:
                state[best_j] = state[i]
                state[i] = 1.0
                inward.append(i)
            else:
                wrong.append(i)
        moved = inward + wrong
        s = self.stroke
        checked = (
            self.geology.blocky_broken[s - 1]
            if c.bearing_check_mode == "paper"
            else (self.geology.blocky_broken[s])
        )
        failed = (c.bearing_check_mode == "code" or s > 0) and any(state[k] == 0 for k in checked)
        good = sum(1 for v in state if v > 0)
        if good < n * c.good_cutter_threshold:
            r = -1.0
        elif c.check_bearing_failure and failed:
            r = c.bearing_failure_penalty
        elif not replaced and not moved:
            r = good / n
        else:
            w = [1.0 + k / (n - 1) for k in range(n)]
            c_w = sum(w)
            acted = replaced + moved
            r = (
                good / n
                - c.alpha * sum(w[k] for k in replaced) / c_w
                - c.beta * sum(w[k] for k in moved) / c_w
                - c.gamma * (max(acted) - min(acted) + 1) / n
                - c.delta
            )
        rotations = c.stroke_length / (self.geology.penetration[s] / 1000)
        for k in range(n):
            radius = (k + 1) * c.track_spacing - c.track_spacing / 2
            state[k] = max(state[k] - rotations * 2 * math.pi * radius / c.cutter_life, 0.0)
        for k in self.geology.blocky_broken[s]:
            state[k] = 0.0
        self.stroke += 1
        return r
