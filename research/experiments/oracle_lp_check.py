"""How exact is the perfect-foresight planner? On short episodes, the LP relaxation of the whole
replacement-only problem, solved by HiGHS (scipy), against the planner's reward.

    python -m research.experiments.oracle_lp_check --strokes 100 --episodes 10 \
        --out research/results/oracle_lp_check.json

The LP has one flow per cutter over its renewal strokes (the arcs the planner's dynamic programme
uses) and, per stroke, a mix of entry intervals that must cover every renewal there; it is the
LP whose dual the planner's Lagrangian bound approximates. LP >= the best plan >= the planner, so
where the LP equals the planner's reward the planner's plan is optimal. Too large for 1000-stroke
episodes (millions of arcs); 100 strokes take seconds each.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from research.experiments.reports import command_line, save_report
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE
from tbmsim.oracle import OracleSettings, foresight, plan_episode


def lp_bound(config: SiteConfig, seed: int, milp_seconds: float = 0.0) -> tuple[float, dict]:
    """The LP relaxation's optimum, an upper bound on every replacement-only plan, and with
    ``milp_seconds`` > 0 the integer programme's (HiGHS branch and bound, that time limit):
    ``{"optimum": best plan found, "bound": HiGHS's dual bound, "status": ...}``."""
    env = CutterChangingEnv(config=config)
    env.reset(seed=seed)
    fs = foresight(env)
    T, n = fs.T, fs.n
    cutter, start, end, value = [], [], [], []
    for i in range(n):
        for e in range(T):
            d = int(fs.death[i, e])
            ends = list(range(e + 1, d)) if fs.early[i, e] else []
            ends += range(d, int(fs.last[i, e]) + 1)
            for k in ends:
                cutter.append(i)
                start.append(e)
                end.append(k)
                value.append((min(k, d) - e) / n - (fs.renew_cost[i] if k < T else 0.0))
    cutter, start, end = np.array(cutter), np.array(start), np.array(end)
    arcs = len(value)
    intervals = [(e, lo, hi) for e in range(1, T) for lo in range(n) for hi in range(lo, n)]
    cost = np.array([config.delta + config.gamma * (hi - lo + 1) / n for _, lo, hi in intervals])
    # Flow conservation at each (cutter, stroke) node; node (i, 0) sends one unit.
    into = end < T
    rows = np.concatenate([cutter * T + start, (cutter * T + end)[into]])
    cols = np.concatenate([np.arange(arcs), np.arange(arcs)[into]])
    vals = np.concatenate([-np.ones(arcs), np.ones(into.sum())])
    a_eq = sp.csr_matrix((vals, (rows, cols)), shape=(n * T, arcs + len(intervals)))
    b_eq = np.zeros(n * T)
    b_eq[np.arange(n) * T] = -1.0
    # A renewal of cutter i at stroke e needs an entry interval at e that covers i.
    q_rows, q_cols = [], []
    for q, (e, lo, hi) in enumerate(intervals):
        q_rows.extend(i * T + e for i in range(lo, hi + 1))
        q_cols.extend([arcs + q] * (hi - lo + 1))
    rows = np.concatenate([(cutter * T + end)[into], q_rows])
    cols = np.concatenate([np.arange(arcs)[into], q_cols])
    vals = np.concatenate([np.ones(into.sum()), -np.ones(len(q_rows))])
    a_ub = sp.csr_matrix((vals, (rows, cols)), shape=(n * T, arcs + len(intervals)))
    objective = -np.concatenate([np.array(value), -cost])
    res = linprog(objective, A_ub=a_ub, b_ub=np.zeros(n * T), A_eq=a_eq, b_eq=b_eq,
                  bounds=(0, None), method="highs")
    if res.status != 0:
        raise RuntimeError(f"seed {seed}: the LP did not solve: {res.message}")
    exact: dict = {}
    if milp_seconds > 0:
        from scipy.optimize import Bounds, LinearConstraint, milp

        mip = milp(
            objective,
            constraints=[LinearConstraint(a_eq, b_eq, b_eq), LinearConstraint(a_ub, -np.inf, 0)],
            integrality=np.ones(objective.size),
            bounds=Bounds(0, 1),
            options={"time_limit": milp_seconds, "mip_rel_gap": 1e-9},
        )
        exact = {
            "optimum": None if mip.x is None else float(-mip.fun),
            "bound": float(-mip.mip_dual_bound) if mip.mip_dual_bound is not None else None,
            "status": mip.message,
        }
    return float(-res.fun), exact


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strokes", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=TEST_SEED_BASE)
    parser.add_argument("--milp-seconds", type=float, default=0.0,
                        help="where the LP is above the planner, solve the integer programme "
                        "with this time limit (0: no)")
    parser.add_argument("--out", type=Path, default=Path("research/results/oracle_lp_check.json"))
    args = parser.parse_args(argv)
    config = SiteConfig(strokes_per_episode=args.strokes)
    rows = []
    for seed in range(args.seed, args.seed + args.episodes):
        result = plan_episode(seed, config, OracleSettings())
        started = time.perf_counter()
        lp, _ = lp_bound(config, seed)
        rows.append({
            "seed": seed, "planner": result.reward, "best_rule": result.best_rule_reward,
            "lagrangian_bound": result.upper_bound, "lp_bound": lp,
            "lp_minus_planner": lp - result.reward, "lp_seconds": time.perf_counter() - started,
        })
        if args.milp_seconds > 0 and lp - result.reward > 1e-6:
            rows[-1]["milp"] = lp_bound(config, seed, args.milp_seconds)[1]
        print(json.dumps(rows[-1]), flush=True)
    gaps = np.array([r["lp_minus_planner"] for r in rows])
    report = {
        "command": command_line("research.experiments.oracle_lp_check", argv),
        "strokes": args.strokes,
        "proved_optimal": int((gaps < 1e-6).sum()),
        "episodes": len(rows),
        "mean_lp_minus_planner": float(gaps.mean()),
        "max_lp_minus_planner": float(gaps.max()),
        "mean_lagrangian_minus_lp": float(np.mean([r["lagrangian_bound"] - r["lp_bound"]
                                                   for r in rows])),
        "per_seed": rows,
    }
    save_report(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
