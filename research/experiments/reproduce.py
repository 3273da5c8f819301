"""Train research.train on several seeds one after another and count how many beat the rules
on the held-out seeds.

    python -m research.experiments.reproduce --seeds 0 1 2 --timesteps 250000 \
        --runs-dir runs/reproduce --out research/results/reproduce.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from research import train


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=250_000)
    parser.add_argument("--test-episodes", type=int, default=100)
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/reproduce"))
    parser.add_argument("--out", type=Path, default=Path("research/results/reproduce.json"))
    parser.add_argument("train_args", nargs="*", help="more research.train options after --")
    args = parser.parse_args(argv)
    runs = []
    for seed in args.seeds:
        out = args.runs_dir / f"seed-{seed}"
        train.main(
            [
                "--seed",
                str(seed),
                "--timesteps",
                str(args.timesteps),
                "--out",
                str(out),
                "--test-episodes",
                str(args.test_episodes),
                *args.train_args,
            ]
        )
        summary = json.loads((out / "summary.json").read_text())
        test = summary["test"]
        runs.append(
            {
                "seed": seed,
                "wall_s": summary["wall_s"],
                "agent_mean": test["agent"]["mean"],
                "paired_vs_threshold": test["paired_agent_minus"]["threshold"],
                "paired_vs_wear_forecast": test["paired_agent_minus"]["wear_forecast"],
                "paired_vs_demonstrator": test["paired_agent_minus"]["demonstrator"],
            }
        )
    best_repo_rule = max(("threshold", "wear_forecast"), key=lambda k: test[k]["mean"])
    report = {
        "timesteps": args.timesteps,
        "train_args": args.train_args,
        "best_repo_rule": test[best_repo_rule]["policy"],
        "best_repo_rule_mean": test[best_repo_rule]["mean"],
        "demonstrator_mean": test["demonstrator"]["mean"],
        "runs": runs,
        "beat_best_repo_rule": sum(r["agent_mean"] > test[best_repo_rule]["mean"] for r in runs),
        "beat_best_repo_rule_significantly": sum(
            r[f"paired_vs_{best_repo_rule}"]["low"] > 0 for r in runs
        ),
        "of": len(runs),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
