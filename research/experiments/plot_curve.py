"""Learning curve of research.train runs: validation reward against wall time and steps, with
the rules' scores on the same validation seeds as reference lines.

    python -m research.experiments.plot_curve RUN_DIR [RUN_DIR ...] --out docs/learning_curve.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from research.train import load_rule  # noqa: E402
from tbmsim.config import SiteConfig  # noqa: E402
from tbmsim.evaluation import evaluate  # noqa: E402
from tbmsim.policies import ThresholdRule, best_rule  # noqa: E402


def critic_wall_s(summary: dict) -> float:
    """Wall time of the candidate critic a research.distill run learned from (0 without)."""
    command = summary.get("command", [])
    if "--critic" not in command:
        return 0.0
    folder = Path(command[command.index("--critic") + 1])
    return float(json.loads((folder / "summary.json").read_text())["wall_s"])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, default=Path("docs/learning_curve.png"))
    parser.add_argument("--rule-settings", type=Path, default=Path("research/results/rules.json"))
    parser.add_argument(
        "--best-rule",
        action="store_true",
        help="reference the repo's best rule (research.distill's demonstrator) instead of the "
        "--rule-settings urgency rule",
    )
    parser.add_argument(
        "--title", default="Behaviour cloning + DAgger of the urgency rule (research.train)"
    )
    parser.add_argument(
        "--critic-cost",
        action="store_true",
        help="start each research.distill --expert critic run's wall time at its critic's "
        "(the research.candidate_critic run named by --critic in its command)",
    )
    args = parser.parse_args(argv)
    summaries = [json.loads((r / "summary.json").read_text()) for r in args.runs]
    curves = [json.loads((r / "curve.json").read_text()) for r in args.runs]
    if args.critic_cost:
        for summary, curve in zip(summaries, curves, strict=True):
            offset = critic_wall_s(summary)
            for point in curve:
                point["wall_s"] += offset
    config = SiteConfig().with_overrides(**summaries[0]["site_overrides"])
    first, count = summaries[0]["validation_seeds"]
    references = {
        "threshold rule": evaluate(ThresholdRule(), config, count, first).reward.mean,
    }
    if args.best_rule:
        rule = best_rule(config=config)
        references[f"{rule.name} (best rule)"] = evaluate(rule, config, count, first).reward.mean
    else:
        references["urgency rule (demonstrator)"] = evaluate(
            load_rule(config, args.rule_settings), config, count, first
        ).reward.mean
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for run, curve in zip(args.runs, curves, strict=True):
        label = run.name
        axes[0].plot(
            [p["wall_s"] / 60 for p in curve], [p["validation"] for p in curve], "o-", label=label
        )
        axes[1].plot(
            [p["steps"] for p in curve], [p["validation"] for p in curve], "o-", label=label
        )
    for ax in axes:
        for (name, value), style in zip(references.items(), ("--", ":"), strict=True):
            ax.axhline(value, color="k", linestyle=style, label=f"{name} {value:.1f}")
        ax.set_ylim(bottom=max(min(p["validation"] for c in curves for p in c) - 2, 960))
        ax.grid(alpha=0.3)
    axes[0].set_xlabel(
        "wall time [min] (2 shared CPU cores"
        + (", from the critic's labelling)" if args.critic_cost else ")")
    )
    axes[1].set_xlabel("environment strokes")
    axes[0].set_ylabel(f"mean validation reward ({count} episodes)")
    axes[1].legend(fontsize=8, loc="lower right")
    fig.suptitle(args.title)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(json.dumps({"out": str(args.out), "references": references}))


if __name__ == "__main__":
    main()
