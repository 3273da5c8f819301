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

:func:`critic_continuation` turns a checkpoint's candidate critic (``CriticRule``) into arrays
the same kernel runs: with it, a rollout's first entries after the candidate's stroke take the
critic's plan over the rule's (its network evaluated in the loop, in float64).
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
    "CriticContinuation",
    "Futures",
    "critic_continuation",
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


@dataclass(frozen=True)
class CriticContinuation:
    """A :class:`tbmsim.candidates.CriticRule` as arrays the compiled rollout can run: at a
    rollout's entries after the first stroke it lists the critic's candidate families (the
    rule's plan first, then each family's distinct plan), asks the critic's network for each
    family's predicted advantage and takes the best one above ``margin``, else the rule's plan:
    the critic's own policy, in float64.

    ``features``: the critic's input blocks in order (0 cutter life, 1 the rule's plan, 2 strokes
    left at mean wear over ``strokes_left_scale``, clipped to 0..1, 3 cutter at 0); ``layers``:
    (weight, bias) of its linear layers, ReLU between them."""

    features: np.ndarray  # int64 codes
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    wear: np.ndarray
    horizons: np.ndarray
    span_horizons: np.ndarray
    life_levels: np.ndarray
    margin: float
    strokes_left_scale: float


_FEATURE_CODES = {"cutter_life": 0, "rule_plan": 1, "strokes_left": 2, "cutter_broken": 3}


def critic_continuation(critic_rule, config: SiteConfig) -> CriticContinuation:
    """The arrays of a :class:`tbmsim.candidates.CriticRule` (a checkpoint's ``feature_critic``)
    for :func:`urgency_rollout_returns`' ``continuation``. Its rule must be the rollout's own
    urgency rule (the caller checks); a ValueError for inputs or a network it cannot run."""
    from torch import nn

    from tbmsim.checkpoint.features import STROKES_LEFT_SCALE

    unknown = [f for f in critic_rule.input_features if f not in _FEATURE_CODES]
    if unknown:
        raise ValueError(f"the compiled continuation cannot build the critic inputs {unknown}")
    layers = [m for m in critic_rule.critic.net if isinstance(m, nn.Linear)]
    if len(layers) != 3:
        raise ValueError("the compiled continuation runs a critic of three linear layers")
    n = config.n_cutters
    if layers[0].in_features != n * len(critic_rule.input_features):
        raise ValueError("the critic's inputs do not fit the site")
    if layers[-1].out_features != len(critic_rule.families):
        raise ValueError("the critic's outputs do not fit its families")

    def f64(t) -> np.ndarray:
        return np.ascontiguousarray(t.detach().numpy(), dtype=np.float64)

    return CriticContinuation(
        np.array([_FEATURE_CODES[f] for f in critic_rule.input_features], dtype=np.int64),
        tuple(f64(m.weight) for m in layers),
        tuple(f64(m.bias) for m in layers),
        np.asarray(critic_rule.wear, dtype=np.float64),
        np.asarray(critic_rule.horizons, dtype=np.float64),
        np.asarray(critic_rule.span_horizons, dtype=np.float64),
        np.asarray(critic_rule.life_levels, dtype=np.float64),
        float(critic_rule.margin),
        float(STROKES_LEFT_SCALE),
    )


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


@numba.njit(cache=True, nogil=True, fastmath=True)
def _critic_mask(  # pragma: no cover - compiled; checked against CriticRule's own rollout
    state, mask, codes, w1, b1, w2, b2, w3, b3, c_wear, horizons, span_horizons, levels,
    margin, scale, families, inputs, hidden1, hidden2,
):
    """The critic's plan for an entry state whose rule plan is in ``mask``, into ``mask``
    (``tbmsim.candidates.CriticRule.plan_given``); ``families``, ``inputs``, ``hidden*``:
    scratch arrays."""
    n = state.shape[0]
    nh, ns, nl = horizons.shape[0], span_horizons.shape[0], levels.shape[0]
    lo, hi = n, -1
    for i in range(n):
        if state[i] <= 0.0:
            if i < lo:
                lo = i
            hi = i
    # The families' masks, in candidate_plans' order: broken, fails<h, span fails<h, life<l.
    f = 0
    for i in range(n):
        families[f, i] = state[i] <= 0.0
    for h in range(nh):
        f += 1
        for i in range(n):
            families[f, i] = state[i] <= 0.0 or state[i] / c_wear[i] < horizons[h]
    for h in range(ns):
        f += 1
        for i in range(n):
            families[f, i] = state[i] <= 0.0 or (
                lo <= i <= hi and state[i] / c_wear[i] < span_horizons[h]
            )
    for h in range(nl):
        f += 1
        for i in range(n):
            families[f, i] = state[i] <= 0.0 or state[i] < levels[h]
    count = f + 1
    # The critic's inputs, then its three layers (ReLU between).
    for b in range(codes.shape[0]):
        code = codes[b]
        for i in range(n):
            if code == 0:
                x = state[i]
            elif code == 1:
                x = 1.0 if mask[i] else 0.0
            elif code == 2:
                x = state[i] / c_wear[i] / scale
                x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
            else:
                x = 1.0 if state[i] <= 0.0 else 0.0
            inputs[b * n + i] = x
    for j in range(w1.shape[0]):
        acc = b1[j]
        for i in range(w1.shape[1]):
            acc += w1[j, i] * inputs[i]
        hidden1[j] = acc if acc > 0.0 else 0.0
    for j in range(w2.shape[0]):
        acc = b2[j]
        for i in range(w2.shape[1]):
            acc += w2[j, i] * hidden1[i]
        hidden2[j] = acc if acc > 0.0 else 0.0
    best, best_value = -1, -np.inf
    for f in range(count):
        # A family whose plan equals the rule's or an earlier family's is no candidate.
        distinct = False
        for i in range(n):
            if families[f, i] != mask[i]:
                distinct = True
                break
        if not distinct:
            continue
        for g in range(f):
            same = True
            for i in range(n):
                if families[f, i] != families[g, i]:
                    same = False
                    break
            if same:
                distinct = False
                break
        if not distinct:
            continue
        value = b3[f]
        for i in range(w3.shape[1]):
            value += w3[f, i] * hidden2[i]
        if value > best_value:
            best, best_value = f, value
    if best >= 0 and best_value > margin:
        for i in range(n):
            mask[i] = families[best, i]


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
    critic_entries,
    codes,
    w1,
    b1,
    w2,
    b2,
    w3,
    b3,
    c_wear,
    horizons,
    span_horizons,
    levels,
    margin,
    scale,
    end_strokes,
):
    n_candidates, n = first_masks.shape
    count, strokes = rotations.shape
    totals = np.zeros((n_candidates, count))
    state = np.empty(n)
    mask = np.empty(n, dtype=np.bool_)
    families = np.empty(
        (1 + horizons.shape[0] + span_horizons.shape[0] + levels.shape[0], n), dtype=np.bool_
    )
    inputs = np.empty(w1.shape[1])
    hidden1 = np.empty(w1.shape[0])
    hidden2 = np.empty(w2.shape[0])
    for c in range(n_candidates):
        for k in range(count):
            state[:] = life
            total = 0.0
            entries = 0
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
                        # Near the drive's end the rule looks no further than the end: a
                        # cutter that lasts until then needs no renewal.
                        ahead = horizon
                        if end_strokes >= 0 and end_strokes - s < ahead:
                            ahead = float(end_strokes - s)
                        urgency_mask(state, mean_wear, ahead, urgency, span_bonus, mask)
                        if entries < critic_entries:
                            _critic_mask(
                                state, mask, codes, w1, b1, w2, b2, w3, b3, c_wear, horizons,
                                span_horizons, levels, margin, scale, families, inputs,
                                hidden1, hidden2,
                            )
                        entries += 1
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
    continuation: CriticContinuation | None = None,
    critic_entries: int = 0,
    strokes_left: int | None = None,
) -> np.ndarray:
    """Return of replacing the cutters of each ``first_masks`` row now, then following the
    urgency rule (``rule_params``: its horizon, urgency and span_bonus; ``mean_wear``: its
    site's mean wear per stroke), on every future: (C, K).

    Stroke 0 of every future is the current stroke: the plan is rewarded on the state after it,
    as the environment does, then the stroke is bored. ``terminal_price`` credits the life left
    after the last stroke at that many times each cutter's replacement penalty
    (alpha * w_i / C_w): without it a plan that renews more looks worse than it is, since the
    rollout sees the cost of renewing but not all the life it bought.

    ``continuation`` (:func:`critic_continuation`) with ``critic_entries`` > 0: the first
    ``critic_entries`` entries of each future after stroke 0 take the critic's plan over the
    rule's (the critic's own policy, a better base policy than the rule), later ones the rule's.

    ``strokes_left``: the strokes left to the end of the drive from stroke 0 (None: it goes on).
    At a later entry the rule then looks ahead no further than the end, the lesser of its
    horizon and the strokes left (the end-aware urgency rule): a cutter that lasts until the
    end is not renewed. The futures themselves are the caller's to cut at the end.
    """
    masks = np.ascontiguousarray(np.atleast_2d(np.asarray(first_masks, dtype=np.bool_)))
    n = config.n_cutters
    if masks.shape[1] != n or np.asarray(life).shape != (n,):
        raise ValueError(f"life and plans must be for {n} cutters")
    if critic_entries < 0:
        raise ValueError("critic_entries must be at least 0")
    if critic_entries and continuation is None:
        raise ValueError("critic_entries needs a continuation")
    if strokes_left is not None and strokes_left < 1:
        raise ValueError(f"strokes_left must be at least 1, got {strokes_left}")
    if continuation is None or not critic_entries:
        continuation = _NO_CRITIC
    c = continuation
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
        int(critic_entries),
        c.features,
        *(a for pair in zip(c.weights, c.biases, strict=True) for a in pair),
        c.wear if c.wear.shape == (n,) else np.ones(n),
        c.horizons,
        c.span_horizons,
        c.life_levels,
        float(c.margin),
        float(c.strokes_left_scale),
        -1 if strokes_left is None else int(strokes_left),
    )


# What the kernel is given when no critic continues (never read: ``critic_entries`` is 0).
_NO_CRITIC = CriticContinuation(
    np.zeros(0, dtype=np.int64),
    (np.zeros((1, 0)), np.zeros((1, 1)), np.zeros((1, 1))),
    (np.zeros(1), np.zeros(1), np.zeros(1)),
    np.zeros(0),
    np.zeros(0),
    np.zeros(0),
    np.zeros(0),
    0.0,
    1.0,
)
