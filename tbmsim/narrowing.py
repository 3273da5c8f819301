"""Narrowing an entry's span with inward moves.

An entry pays ``gamma * (d_c + 1) / n`` for its span ``d_c``, the largest minus the smallest
index acted on, and a move is acted on at its source (docs/model.md, 6.1): moving the used
cutter at ``s`` onto a position ``t < s`` (the cutter at ``t`` is taken out, ``s`` gets a new
one) serves ``t`` without reaching in to ``t``. Where an entry renews a cutter far inward of
the others (a blocky break near the centre and another near the gauge), handing the inner
positions to used cutters from the rest of the span narrows the span by the gap between them.

A move costs ``beta * w_s / C_w``, 4 to 13 times a replacement, and the cutter it puts at ``t``
is a used one. An inner position wears slowly (wear grows with the radius), so a used cutter
there lasts several times as many strokes as it would have at ``s``.

:func:`narrow_span` weighs, for each k, turning the k innermost renewals of a replacement-only
plan into moves. Each move's source lies inside what is left of the span and has life left:
either a renewal of the plan (it gets its new cutter all the same) or a cutter the plan leaves
alone (renewed now, its used cutter kept at ``t``). It counts:
- the span saved;
- the move's price against the replacements it stands for;
- the life the moves give up or renew.

Life is priced at ``life_price`` times each cutter's replacement penalty per unit of life, as
the rollout planner credits the life left after its futures. The plan that scores best is
returned, the plan itself where no k gains.

The sources are chosen greedily, innermost target first, each the cheapest left. This is a
heuristic, not an exact assignment. It narrows one entry by its own stroke's terms; the rollout
planner applies it to the plan it chose (:class:`tbmsim.planner.RolloutPlanner`, ``narrow_span``).
"""

from __future__ import annotations

import numpy as np

from tbmsim.actions import Move, Plan
from tbmsim.config import SiteConfig

__all__ = ["narrow_span"]


def narrow_span(life: np.ndarray, plan: Plan, config: SiteConfig, life_price: float) -> Plan:
    """``plan`` with its innermost renewals handed to used cutters moved in, where that gains
    by the terms of the module docstring; ``plan`` itself where nothing gains, where it already
    moves cutters or where it renews fewer than two."""
    if plan.moves or len(plan.replace) < 2:
        return plan
    if life_price < 0:
        raise ValueError(f"life_price must be at least 0, got {life_price}")
    life = np.asarray(life, dtype=np.float64)
    n = config.n_cutters
    if life.shape != (n,):
        raise ValueError(f"life must have {n} values")
    weight = np.asarray(config.cutter_weights, dtype=np.float64) / config.cutter_weight_sum
    alpha, beta, gamma = config.alpha, config.beta, config.gamma
    renewals = list(plan.replace)
    renewed = np.zeros(n, dtype=np.bool_)
    renewed[renewals] = True
    worn = 1.0 - life
    # What a move from each source costs, before the target's own terms: its price, less the
    # replacement it stands for (a renewal) or plus the life renewed at it (a cutter left alone).
    source_cost = np.where(
        renewed, (beta - alpha) * weight, beta * weight - life_price * alpha * weight * worn
    )
    usable = life > 0.0
    hi = renewals[-1]
    best_gain, best_plan = 0.0, plan
    for k in range(1, len(renewals)):
        lo = renewals[k]
        # Whatever sources serve the k targets, the span then starts at renewals[k]: the
        # saving is fixed by k, and the moves' cost decides.
        saved = gamma * (lo - renewals[0]) / n
        pool = np.flatnonzero(usable[lo : hi + 1]) + lo
        if len(pool) < k:
            continue
        pool_cost, pool_worn = source_cost[pool], worn[pool]
        free = np.ones(len(pool), dtype=np.bool_)
        moves, cost = [], 0.0
        for target in renewals[:k]:
            per_source = (
                pool_cost + life_price * alpha * weight[target] * pool_worn
                - alpha * weight[target]
            )
            pick = int(np.argmin(np.where(free, per_source, np.inf)))
            free[pick] = False
            cost += float(per_source[pick])
            moves.append(Move(int(pool[pick]), target))
        gain = saved - cost
        if gain > best_gain + 1e-12:
            sources = {m.source for m in moves}
            best_gain = gain
            best_plan = Plan(tuple(i for i in renewals[k:] if i not in sources), tuple(moves))
    return best_plan
