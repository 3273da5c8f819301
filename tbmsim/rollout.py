"""Sampled futures of a site and fast rollouts of the urgency rule over them.

A planner that sees only the cutter lives scores a plan by what happens after it on geologies it
draws itself: :func:`sample_futures` draws ``K`` fresh geologies of ``H`` strokes at once (the
same walks, eq. 1-3 and Table 1 as :mod:`tbmsim.geology`, vectorised over the futures), and
:func:`urgency_rollout_returns` plays each candidate plan now and the urgency rule afterwards on
every future, in one numba-compiled loop.

The per-future Python loop this replaces (``research.improve.rollout_returns``) spends about a
second per entry state on a 62-cutter head with fast-wearing cutters, where the rule enters at
nearly every stroke of some future; the kernel gives the same returns (a test compares them on
the same futures) in milliseconds, which is what lets the trainer label candidate plans on any
site within its time budget.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from tbmsim.config import SiteConfig
from tbmsim.geology import (
    WALK_STEP,
    blocky_chance,
    fpi_blocky,
    penetration_rate,
    thrust_force,
)

__all__ = [
    "Futures",
    "futures_rng",
    "ground_positions",
    "last_rotations",
    "sample_futures",
    "urgency_mask",
    "urgency_rollout_returns",
]


@dataclass(frozen=True)
class Futures:
    """``K`` sampled futures of ``H`` strokes each, as a rollout consumes them.

    ``rotations[k, s]``: cutterhead rotations to bore stroke ``s`` of future ``k``
    (``l_s / (p / 1000)``); ``broken[k, s, i]``: the blocky event at the end of that stroke
    breaks cutter ``i``. Cutter ``i`` loses ``rotations[k, s] * rolling_distance_i / c_l``
    of life in that stroke, the environment's own product.
    """

    rotations: np.ndarray
    broken: np.ndarray

    @property
    def count(self) -> int:
        return self.rotations.shape[0]

    @property
    def horizon(self) -> int:
        return self.rotations.shape[1]

    def wear(self, config: SiteConfig) -> np.ndarray:
        """Life lost per future, stroke and cutter, (K, H, n)."""
        per_rotation = config.rolling_distances / config.cutter_life
        return self.rotations[:, :, None] * per_rotation[None, None, :]


def _bounded_walks(
    rng: np.random.Generator, count: int, steps: int, start: np.ndarray | None = None
) -> np.ndarray:
    """``count`` walks of :func:`tbmsim.geology.bounded_random_walk`, side by side (K, H);
    ``start``: where each walk is before its first step (None: uniform, as a fresh walk)."""
    x = rng.uniform(0.0, 1.0, size=count) if start is None else np.asarray(start, dtype=float)
    moves = rng.uniform(-WALK_STEP, WALK_STEP, size=(count, steps))
    out = np.empty((count, steps))
    for s in range(steps):
        nxt = x + moves[:, s]
        x = np.where((nxt >= 0.0) & (nxt <= 1.0), nxt, x - moves[:, s])
        out[:, s] = x
    return out


def last_rotations(
    config: SiteConfig, previous: np.ndarray | None, life: np.ndarray
) -> float | None:
    """Cutterhead rotations of the stroke just bored, read from the wear it left: ``previous``
    is the life before that stroke's plan (the last observation), ``life`` the life now. Only
    cutters whose life went down and is not 0 count (a renewed cutter's went up, a broken or
    worn-out one's is cut at 0); the median of their wear over their rolling distance per
    rotation. None without a previous state or such a cutter."""
    if previous is None:
        return None
    previous = np.asarray(previous, dtype=np.float64)
    life = np.asarray(life, dtype=np.float64)
    if previous.shape != life.shape:
        return None
    worn = (life > 0.0) & (life < previous)
    if not worn.any():
        return None
    per_rotation = config.rolling_distances / config.cutter_life
    return float(np.median((previous[worn] - life[worn]) / per_rotation[worn]))


def _penetration(config: SiteConfig, jv_position: np.ndarray, ucs_position: np.ndarray):
    jv = np.asarray(jv_position) * (config.jv_high - config.jv_low) + config.jv_low
    ucs = config.ucs_center + np.asarray(ucs_position) * config.ucs_range
    thrust = thrust_force(jv, config.cutterhead_diameter)
    return penetration_rate(thrust, fpi_blocky(jv, ucs), config.cutterhead_diameter)


def _bisect(increasing, target: float, size: int, steps: int = 40) -> np.ndarray:
    """Where on [0, 1] the increasing function reaches ``target``, by bisection (vectorised)."""
    lo, hi = np.zeros(size), np.ones(size)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        low = increasing(mid) < target
        lo, hi = np.where(low, mid, lo), np.where(low, hi, mid)
    return 0.5 * (lo + hi)


def ground_positions(
    config: SiteConfig, rotations: float, uniform: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Walk positions (joint count, UCS; each 0..1) of ground that gives ``rotations`` per
    stroke, one pair per value of ``uniform`` (0..1): eq. 1-3 inverted. Penetration rises with
    Jv and falls with UCS; the UCS position is spread uniformly over the positions where some
    joint count gives the penetration, the joint count is then the one that does (bisection).
    Where no ground gives it, the nearest end."""
    target = config.stroke_length * 1000.0 / rotations  # penetration, mm/rot
    uniform = np.asarray(uniform, dtype=np.float64)
    one = np.ones(1)
    # Highest UCS position with p(Jv high, UCS) >= target; lowest with p(Jv low, UCS) <= target.
    top = _bisect(lambda u: -_penetration(config, one, u), -target, 1)[0]
    bottom = _bisect(lambda u: -_penetration(config, 0 * one, u), -target, 1)[0]
    ucs = bottom + uniform * max(top - bottom, 0.0)
    jv = _bisect(lambda x: _penetration(config, x, ucs), target, len(ucs))
    return jv, ucs


def sample_futures(
    config: SiteConfig,
    rng: np.random.Generator,
    count: int,
    horizon: int,
    rotations: float | None = None,
) -> Futures:
    """``count`` geologies of ``horizon`` strokes from ``rng``. Without ``rotations`` the walks
    start anew (the ground is unknown, only the cutter lives). With ``rotations``, the rotations
    of the stroke just bored (:func:`last_rotations`), the walks start in ground that gives
    them: the UCS walk where it may be (uniform), the joint-count walk where it then has to be
    (:func:`ground_positions`); both go on from there. The past only, no foresight."""
    if count < 1 or horizon < 1:
        raise ValueError("count and horizon must be at least 1")
    if rotations is None:
        jv_walk = _bounded_walks(rng, count, horizon)
        ucs_walk = _bounded_walks(rng, count, horizon)
    else:
        jv_start, ucs_start = ground_positions(config, rotations, rng.uniform(size=count))
        jv_walk = _bounded_walks(rng, count, horizon, jv_start)
        ucs_walk = _bounded_walks(rng, count, horizon, ucs_start)
    jv = jv_walk * (config.jv_high - config.jv_low) + config.jv_low
    ucs = config.ucs_center + ucs_walk * config.ucs_range
    fpi = fpi_blocky(jv, ucs)
    thrust = thrust_force(jv, config.cutterhead_diameter)
    penetration = penetration_rate(thrust, fpi, config.cutterhead_diameter)
    rotations = config.stroke_length / (penetration / 1000.0)
    n = config.n_cutters
    broken = np.zeros((count, horizon, n), dtype=np.bool_)
    hits = np.flatnonzero(
        rng.random((count, horizon)) < blocky_chance(fpi, config.blocky_rate_scale)
    )
    if len(hits):
        sizes = rng.integers(1, config.blocky_max_cutters + 1, size=len(hits))
        # A random permutation per event; its first ``size`` cutters are distinct random ones.
        order = np.argsort(rng.random((len(hits), n)), axis=1)
        chosen = np.arange(n)[None, :] < sizes[:, None]
        flat = broken.reshape(count * horizon, n)
        rows = np.repeat(hits, sizes)
        flat[rows, order[chosen]] = True
    return Futures(rotations, broken)


def futures_rng(seed: int, life: np.ndarray) -> np.random.Generator:
    """A generator seeded by ``seed`` and the state itself: the same state always gets the same
    futures, so labels of a state agree however the episodes are split or revisited."""
    digest = hashlib.blake2b(np.asarray(life, dtype=np.float32).tobytes(), digest_size=8)
    return np.random.default_rng([seed, int.from_bytes(digest.digest(), "little")])


@numba.njit(cache=True, nogil=True)
def urgency_mask(state, mean_wear, horizon, urgency, span_bonus, mask):  # pragma: no cover
    """``tbmsim.policies.UrgencyRule`` on a state with a cutter at 0, into ``mask``."""
    n = state.shape[0]
    any_worn = False
    soonest = np.inf
    both_lo, both_hi, alone_lo, alone_hi = n, -1, n, -1
    for i in range(n):
        life = state[i]
        if life <= 0.0:
            mask[i] = True
            if i < alone_lo:
                alone_lo = i
            alone_hi = i
            if i < both_lo:
                both_lo = i
            both_hi = i
        else:
            mask[i] = False
            if life < min(mean_wear[i] * horizon, 1.0):
                any_worn = True
                left = life / mean_wear[i]
                if left < soonest:
                    soonest = left
                if i < both_lo:
                    both_lo = i
                both_hi = i
    if any_worn:
        extra_span = (both_hi - both_lo) - (alone_hi - alone_lo)
        keep = soonest < urgency + span_bonus * (1 - extra_span / n)
        for i in range(n):
            if state[i] > 0.0 and state[i] < min(mean_wear[i] * horizon, 1.0):
                mask[i] = keep


@numba.njit(cache=True, nogil=True)
def _rollout_kernel(  # pragma: no cover - compiled; checked against the Python rollout
    life,
    first_masks,
    rotations,
    broken,
    per_rotation,
    mean_wear,
    horizon,
    urgency,
    span_bonus,
    weights,
    weight_sum,
    alpha,
    gamma,
    delta,
    good_threshold,
    check_bearing,
    bearing_penalty,
    paper_check,
    terminal_price,
):
    n_candidates, n = first_masks.shape
    count, strokes = rotations.shape
    totals = np.zeros((n_candidates, count))
    state = np.empty(n)
    mask = np.empty(n, dtype=np.bool_)
    for c in range(n_candidates):
        for k in range(count):
            state[:] = life
            total = 0.0
            for s in range(strokes):
                total += 1.0
                acting = s == 0
                if not acting:
                    for i in range(n):
                        if state[i] <= 0.0:
                            acting = True
                            break
                if acting:
                    if s == 0:
                        mask[:] = first_masks[c]
                    else:
                        urgency_mask(state, mean_wear, horizon, urgency, span_bonus, mask)
                    c_rw = 0.0
                    lo, hi = n, -1
                    for i in range(n):
                        if mask[i]:
                            state[i] = 1.0
                            c_rw += weights[i]
                            if i < lo:
                                lo = i
                            hi = i
                    good = 0
                    for i in range(n):
                        if state[i] != 0.0:
                            good += 1
                    failed = False
                    if paper_check:
                        if s > 0:
                            for i in range(n):
                                if broken[k, s - 1, i] and state[i] == 0.0:
                                    failed = True
                    else:
                        for i in range(n):
                            if broken[k, s, i] and state[i] == 0.0:
                                failed = True
                    if good < n * good_threshold:
                        r = -1.0
                    elif check_bearing and failed:
                        r = bearing_penalty
                    elif hi < 0:
                        r = good / n
                    else:
                        r = good / n - alpha * c_rw / weight_sum - gamma * (hi - lo + 1) / n - delta
                    total += r - 1.0
                for i in range(n):
                    left = state[i] - rotations[k, s] * per_rotation[i]
                    state[i] = left if left > 0.0 else 0.0
                    if broken[k, s, i]:
                        state[i] = 0.0
            if terminal_price != 0.0:
                credit = 0.0
                for i in range(n):
                    credit += state[i] * (terminal_price * alpha * weights[i] / weight_sum)
                total += credit
            totals[c, k] = total
    return totals


def urgency_rollout_returns(
    life: np.ndarray,
    first_masks: np.ndarray | Sequence[np.ndarray],
    futures: Futures,
    rule_params: dict[str, float],
    mean_wear: np.ndarray,
    config: SiteConfig,
    terminal_price: float = 0.0,
) -> np.ndarray:
    """Return of replacing the cutters of each ``first_masks`` row now, then following the
    urgency rule (``rule_params``: its horizon, urgency and span_bonus; ``mean_wear``: its
    site's mean wear per stroke), on every future: (C, K).

    Stroke 0 of every future is the current stroke: the plan is rewarded on the state after it,
    as the environment does, then the stroke is bored. ``terminal_price`` credits the life left
    after the last stroke at that many times each cutter's replacement penalty
    (alpha * w_i / C_w): without it a plan that renews more looks worse than it is, since the
    rollout sees the cost of renewing but not all the life it bought.
    """
    masks = np.ascontiguousarray(np.atleast_2d(np.asarray(first_masks, dtype=np.bool_)))
    n = config.n_cutters
    if masks.shape[1] != n or np.asarray(life).shape != (n,):
        raise ValueError(f"life and plans must be for {n} cutters")
    return _rollout_kernel(
        np.asarray(life, dtype=np.float64),
        masks,
        np.ascontiguousarray(futures.rotations, dtype=np.float64),
        np.ascontiguousarray(futures.broken),
        np.asarray(config.rolling_distances / config.cutter_life, dtype=np.float64),
        np.asarray(mean_wear, dtype=np.float64),
        float(rule_params["horizon"]),
        float(rule_params["urgency"]),
        float(rule_params["span_bonus"]),
        np.asarray(config.cutter_weights, dtype=np.float64),
        float(config.cutter_weight_sum),
        float(config.alpha),
        float(config.gamma),
        float(config.delta),
        float(config.good_cutter_threshold),
        bool(config.check_bearing_failure),
        float(config.bearing_failure_penalty),
        config.bearing_check_mode == "paper",
        float(terminal_price),
    )
