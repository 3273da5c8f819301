"""The ceiling (issue 19): the perfect-foresight planner, the best rule and the default model on
the same held-out episodes, and where the rule's reward goes that the planner keeps.

    python -m research.experiments.oracle_gap --episodes 20 \
        --out research/results/oracle_gap.json --doc docs/results.md

Single process, one episode after another (about a minute each for the planner on one core).
``--doc`` rewrites the section between ``<!-- begin oracle-gap -->`` and ``<!-- end oracle-gap
-->`` of that file (appended when absent) with the tables of this run.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE, EpisodeRecord, run_episode
from tbmsim.oracle import OracleSettings, plan_episode
from tbmsim.policies import best_rule
from trainer.results import write_doc_section

SECTION = "oracle-gap"
LOSS_KEYS = ("entries", "wear_only_entries", "delta", "span", "replacement", "movement",
             "broken", "replaced_cutters")


class PlanReplay:
    """A fixed list of per-stroke plans as a policy (the planner's plan, stroke by stroke)."""

    def __init__(self, plans, name: str = "oracle") -> None:
        self.plans = plans
        self.name = name
        self._stroke = 0

    def reset(self) -> None:
        self._stroke = 0

    def __call__(self, observation):
        plan = self.plans[self._stroke]
        self._stroke += 1
        return plan


def breakdown(record: EpisodeRecord, config: SiteConfig) -> dict[str, float]:
    """What one episode's plan cost, per term of the reward (docs/model.md section 6), and how
    many of its entries no blocky break of the stroke before forced ("wear-only")."""
    n = config.n_cutters
    w = config.cutter_weights
    c_w = float(w.sum())
    out = dict.fromkeys(LOSS_KEYS, 0.0)
    for stroke, info in enumerate(record.infos):
        out["broken"] += (n - info["good_cutters"]) / n
        acted = [*info["replaced"], *info["moved"]]
        if not acted:
            continue
        out["entries"] += 1
        forced = stroke > 0 and bool(record.infos[stroke - 1]["blocky_broken"])
        out["wear_only_entries"] += not forced
        out["delta"] += config.delta
        out["span"] += config.gamma * (max(acted) - min(acted) + 1) / n
        out["replacement"] += config.alpha * float(w[info["replaced"]].sum()) / c_w
        out["movement"] += config.beta * float(w[info["moved"]].sum()) / c_w
        out["replaced_cutters"] += len(info["replaced"])
    out["reward"] = record.total_reward
    out["lost"] = config.strokes_per_episode - record.total_reward
    return out


def paired(a: list[float], b: list[float]) -> dict[str, float]:
    from scipy import stats

    d = np.asarray(a) - np.asarray(b)
    half = float(stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)))
    return {"mean": float(d.mean()), "low": float(d.mean() - half),
            "high": float(d.mean() + half), "n": len(d)}


def run(episodes: int, seed: int, model: str, settings: OracleSettings) -> dict:
    from trainer.__main__ import resolve_model
    from trainer.evaluate import CheckpointPolicy

    config = SiteConfig()
    env = CutterChangingEnv(config=config)
    rule = best_rule(config=config)
    checkpoint = resolve_model(model)
    agent = CheckpointPolicy(checkpoint)
    rows = []
    for s in range(seed, seed + episodes):
        result = plan_episode(s, config, settings)
        oracle_record = run_episode(PlanReplay(result.plans), env, s, keep_infos=True)
        if abs(oracle_record.total_reward - result.reward) > 1e-9:
            raise RuntimeError(f"seed {s}: the oracle's plan does not replay to its reward")
        rule_record = run_episode(rule, env, s, keep_infos=True)
        started = time.perf_counter()
        model_record = run_episode(agent, env, s, keep_infos=True)
        model_seconds = time.perf_counter() - started
        row = {
            **result.summary(),
            "passes": result.passes,
            "model_reward": model_record.total_reward,
            "model_seconds": round(model_seconds, 2),
            "oracle": breakdown(oracle_record, config),
            "rule": breakdown(rule_record, config),
            "model": breakdown(model_record, config),
        }
        rows.append(row)
        print(json.dumps({k: row[k] for k in ("seed", "reward", "best_rule_reward",
                                               "model_reward", "gap", "seconds")}), flush=True)
    oracle = [r["reward"] for r in rows]
    ruled = [r["best_rule_reward"] for r in rows]
    modeled = [r["model_reward"] for r in rows]
    bounds = [r["upper_bound"] for r in rows]
    means = {
        who: {k: float(np.mean([r[who][k] for r in rows])) for k in (*LOSS_KEYS, "lost")}
        for who in ("oracle", "rule", "model")
    }
    return {
        "seeds": [seed, seed + episodes - 1],
        "best_rule": rule.name,
        "model": checkpoint.model_id,
        "settings": settings.__dict__,
        "mean": {"oracle": float(np.mean(oracle)), "best_rule": float(np.mean(ruled)),
                 "model": float(np.mean(modeled)), "upper_bound": float(np.mean(bounds))},
        "oracle_minus_rule": paired(oracle, ruled),
        "model_minus_rule": paired(modeled, ruled),
        "oracle_minus_model": paired(oracle, modeled),
        "bound_minus_oracle": {"mean": float(np.mean(np.subtract(bounds, oracle))),
                               "max": float(np.max(np.subtract(bounds, oracle)))},
        "seconds_per_episode": {"mean": float(np.mean([r["seconds"] for r in rows])),
                                "max": float(np.max([r["seconds"] for r in rows]))},
        "losses_per_episode": means,
        "per_seed": rows,
    }


def _ci(p: dict[str, float]) -> str:
    return f"{p['mean']:+.2f} [{p['low']:+.2f}, {p['high']:+.2f}]"


def markdown(report: dict, command: str) -> str:
    m = report["mean"]
    losses = report["losses_per_episode"]
    lines = [
        f"<!-- begin {SECTION} -->",
        "## The ceiling: the perfect-foresight planner (issue 19)",
        "",
        f"Written by `{command}`; per-seed numbers in "
        "[`research/results/oracle_gap.json`](../research/results/oracle_gap.json). Held-out "
        f"seeds {report['seeds'][0]}..{report['seeds'][1]}, default site. The planner "
        "(`python -m tbmsim oracle`, [`tbmsim/oracle.py`](../tbmsim/oracle.py)) reads each "
        "episode's whole future; its bound is an upper bound on every replacement-only plan of "
        "the episode.",
        "",
        "| policy | mean reward | - best rule, per episode (95% CI) |",
        "|---|---|---|",
        f"| bound on any replacement-only plan | {m['upper_bound']:.2f} | "
        f"{m['upper_bound'] - m['best_rule']:+.2f} |",
        f"| perfect-foresight planner | {m['oracle']:.2f} | {_ci(report['oracle_minus_rule'])} |",
        f"| default model `{report['model']}` | {m['model']:.2f} | "
        f"{_ci(report['model_minus_rule'])} |",
        f"| best rule `{report['best_rule']}` | {m['best_rule']:.2f} | - |",
        "",
        f"Planner - default model: {_ci(report['oracle_minus_model'])}. Bound - planner "
        f"(the optimality gap): {report['bound_minus_oracle']['mean']:.3f} per episode on "
        f"average, at most {report['bound_minus_oracle']['max']:.3f}. Planner time: "
        f"{report['seconds_per_episode']['mean']:.0f} s per episode on average, at most "
        f"{report['seconds_per_episode']['max']:.0f} s (one process).",
        "",
        "Where the reward goes, per episode (the reward is 1000 less these; `broken` is the "
        "cutter-strokes spent at 0, divided by n):",
        "",
        "| per episode | planner | best rule | default model | rule - planner |",
        "|---|---|---|---|---|",
    ]
    names = {
        "lost": "reward lost (1000 - reward)",
        "entries": "entries",
        "wear_only_entries": "entries no blocky break forced",
        "replaced_cutters": "cutters replaced",
        "delta": "entry cost (delta each)",
        "span": "span cost (gamma (d_c + 1) / n)",
        "replacement": "replacement cost (alpha w / C_w)",
        "movement": "movement cost",
        "broken": "cutters at 0 (strokes / n)",
    }
    for key, label in names.items():
        o, r, d = losses["oracle"][key], losses["rule"][key], losses["model"][key]
        fmt = "{:.1f}" if key in ("entries", "wear_only_entries", "replaced_cutters") else "{:.3f}"
        lines.append(
            f"| {label} | {fmt.format(o)} | {fmt.format(r)} | {fmt.format(d)} | "
            f"{fmt.format(r - o)} |"
        )
    lines.append(f"<!-- end {SECTION} -->")
    return "\n".join(lines) + "\n"


def write_section(path: Path, text: str) -> None:
    """Replace this report's marked section of ``path`` (or append it)."""
    write_doc_section(path, text, SECTION)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=TEST_SEED_BASE)
    parser.add_argument("--model", default="critic-plan-0", help="checkpoint folder or model id")
    parser.add_argument("--window", type=int, default=OracleSettings.window)
    parser.add_argument("--bound-iterations", type=int, default=OracleSettings.bound_iterations)
    parser.add_argument("--out", type=Path, default=Path("research/results/oracle_gap.json"))
    parser.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error("--episodes: at least 2 for a paired interval")
    command = "python -m research.experiments.oracle_gap " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    settings = OracleSettings(window=args.window, bound_iterations=args.bound_iterations)
    report = {"command": command, **run(args.episodes, args.seed, args.model, settings)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    text = markdown(report, command)
    if args.doc is not None:
        write_section(args.doc, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
