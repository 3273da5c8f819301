"""The critic-plan recipe on several training seeds: per seed, label and fit a candidate critic
(``research.candidate_critic``), then distil the rule-with-critic into a TD3 actor that also
observes the critic's plan (``research.distill --features ... critic_plan``), and count the
seeds whose actor beats the repo's best rule on the 100 held-out seeds.

    python -m research.experiments.critic_plan_seeds --seeds 0 1 2 3 4 5 6 7 8 9 \
        --runs-dir runs --out research/results/critic_plan_seeds.json

A step whose ``summary.json`` is already in its folder is not run again (a sweep can be resumed,
and one seed's critic can be shared with another run), so the report reads what is on disk. The
time a seed costs is the critic's wall time plus the actor's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from research import candidate_critic, distill

# The recipe of models/critic-plan-0 (docs/agent.md, section 7.4).
CRITIC_ARGS = ["--episodes", "60", "--futures", "64", "--margins", "0", "0.01", "0.02"]
FEATURES = ["cutter_life", "rule_plan", "strokes_left", "critic_plan"]
DISTILL_ARGS = [
    *("--expert", "critic", "--critic-margin", "0.01", "--features", *FEATURES),
    *("--demo-episodes", "50", "--dagger-rounds", "4", "--dagger-episodes", "25"),
    *("--workers", "2", "--test-episodes", "100"),
]


def run_seed(seed: int, runs_dir: Path) -> dict:
    critic_dir = runs_dir / f"critic-seed-{seed}"
    actor_dir = runs_dir / f"critic-plan-{seed}"
    if not (critic_dir / "summary.json").is_file():
        candidate_critic.main([*CRITIC_ARGS, "--seed", str(seed), "--out", str(critic_dir)])
    if not (actor_dir / "summary.json").is_file():
        where = ["--critic", str(critic_dir), "--seed", str(seed), "--out", str(actor_dir)]
        distill.main([*DISTILL_ARGS, *where])
    critic = json.loads((critic_dir / "summary.json").read_text(encoding="utf-8"))
    actor = json.loads((actor_dir / "summary.json").read_text(encoding="utf-8"))
    test = actor["test"]
    return {
        "seed": seed,
        "critic_wall_s": critic["wall_s"],
        "actor_wall_s": actor["wall_s"],
        "wall_s": critic["wall_s"] + actor["wall_s"],
        "critic_validation_minus_rule": critic["by_margin"]["0.01"]["minus_rule"],
        "actor_validation": actor["best_validation"],
        "actor_validation_minus_rule": actor["best_validation"] - actor["rule_validation"],
        "held_out_mean": test["agent"]["mean"],
        "held_out_rule_mean": test["demonstrator"]["mean"],
        "held_out_minus_rule": test["paired_agent_minus"]["demonstrator"],
        "checkpoint": actor["checkpoint"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"))
    parser.add_argument("--out", type=Path, default=Path("research/results/critic_plan_seeds.json"))
    args = parser.parse_args(argv)
    runs = []
    for seed in args.seeds:
        runs.append(run_seed(seed, args.runs_dir))
        print(json.dumps(runs[-1]), flush=True)
    report = {
        "critic_args": CRITIC_ARGS,
        "distill_args": DISTILL_ARGS,
        "held_out_seeds": "2000000..2000099",
        "rule": "the repo's best rule (tbmsim.policies.best_rule)",
        "runs": runs,
        "of": len(runs),
        "beat_rule": sum(r["held_out_minus_rule"]["mean"] > 0 for r in runs),
        "beat_rule_significantly": sum(r["held_out_minus_rule"]["low"] > 0 for r in runs),
        "max_wall_s": max(r["wall_s"] for r in runs),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps({k: v for k, v in report.items() if k != "runs"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
