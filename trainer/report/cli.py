"""``python -m trainer report``: argument parsing and the run of one report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tbmsim.cli_types import non_negative_int, positive_float, positive_int

__all__ = ["FIGURES_HELP", "add_report_parser", "run_report"]

FIGURES_HELP = """\
figures and what each is made from:
  Fig. 7   fig07-learning-paths-ALG.png   validation.csv of every agent of every run of ALG
                                          (runs trained with --seeds N: seeds/seed-S/)
  Fig. 8   fig08-best-runs.png            the best of those paths for each algorithm
  Fig. 9   fig09-training-status-RUN.png  one run's validation.csv (reward; broken, replaced,
                                          moved cutters per stroke) and its TensorBoard event
                                          files (train/*loss*, rollout/ep_rew_mean)
  Fig. A   study-NAME-history.png,        an Optuna study: optimisation history and parallel
           study-NAME-parallel.png,       coordinates (optuna.visualization.matplotlib), the
           study-NAME-learning-paths.png  trials' reported validation rewards
  Fig. 10  fig10-episode-decisions-M.png  the model (--model, default the best run) run on
  Fig. 11  fig11-episode-M.png            episode seed --seed, strokes --strokes A:B
  Fig. 12  fig12-action-map-M.png         the model over --episodes held-out episodes: its
                                          actions embedded with t-SNE (or UMAP), coloured by
                                          mean cutter life, reward, replaced and moved cutters
Every PNG has a CSV of the same name with its numbers; index.html shows them with captions.
RUN_OR_STUDY: a run folder (manifest.json), a folder of run folders (such as models/), an
Optuna storage URL (sqlite:///optuna.db: all its studies, or those named with --study) or a
.db file.
"""


def _strokes(text: str) -> tuple[int, int]:
    from trainer.report.decisions import parse_strokes
    from trainer.report.sources import ReportError

    try:
        return parse_strokes(text)
    except ReportError as err:
        raise argparse.ArgumentTypeError(str(err).partition(": ")[2]) from None


def add_report_parser(sub) -> argparse.ArgumentParser:
    """Register ``report`` on the trainer's subparsers."""
    report = sub.add_parser(
        "report", help="the paper's analysis figures (Fig. 7-12, A.1-A.5) as PNG, CSV and HTML",
        description="Figures of run folders, Optuna studies and a model's decisions, written "
        "as PNGs with the CSV of their numbers and an index.html.",
        epilog=FIGURES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    report.add_argument("sources", nargs="*", metavar="RUN_OR_STUDY",
                        help="run folder, folder of run folders, Optuna storage URL or .db file")
    report.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="folder for the PNGs, CSVs and index.html (created if missing)")
    report.add_argument("--study", action="append", default=[], metavar="NAME",
                        help="Optuna study name (repeatable; with --storage or a URL argument)")
    report.add_argument("--storage", metavar="URL", help="Optuna storage URL of --study")
    report.add_argument("--model", metavar="RUN",
                        help="run folder for Fig. 10-12 (default: the run with the best "
                        "validation reward among those given)")
    report.add_argument("--no-model", action="store_true",
                        help="skip Fig. 10-12 (they run the model over episodes)")
    report.add_argument("--episodes", type=positive_int, default=3,
                        help="held-out episodes for the action map (default 3)")
    report.add_argument("--seed", type=non_negative_int, default=None,
                        help="first episode seed (default tbmsim.evaluation.TEST_SEED_BASE)")
    report.add_argument("--strokes", type=_strokes, default=None, metavar="A:B",
                        help="stroke range of Fig. 10 and 11, A included, B not "
                        "(default 0:100)")
    report.add_argument("--embedding", choices=("tsne", "umap"), default="tsne",
                        help="2-D embedding of the action map (umap needs umap-learn)")
    report.add_argument("--features", choices=("raw", "targets"), default="raw",
                        help="embed the raw action vectors or the decoded per-cutter targets")
    report.add_argument("--perplexity", type=positive_float, default=None,
                        help="t-SNE perplexity (default min(30, (points - 1) / 3))")
    report.add_argument("--max-points", type=positive_int, default=2000,
                        help="most strokes embedded (seeded subsample; default 2000)")
    return report


def run_report(args: argparse.Namespace, argv: list[str]) -> int:
    from tbmsim.checkpoint import CheckpointError
    from trainer.report.build import ReportRequest, build_report
    from trainer.report.sources import ReportError

    request = ReportRequest(
        sources=list(args.sources), out=args.out, studies=list(args.study),
        storage=args.storage, model=args.model, with_model=not args.no_model,
        episodes=args.episodes, seed=args.seed, strokes=args.strokes,
        embedding=args.embedding, features=args.features, perplexity=args.perplexity,
        max_points=args.max_points, command=["python", "-m", "trainer", *argv],
    )
    try:
        index, artifacts = build_report(request)
    except (ReportError, CheckpointError) as err:
        message = " ".join(str(err).split())
        sys.stderr.write(f"python -m trainer report: error: {message}\n")
        return 2
    print(f"{len(artifacts)} figures written; open {index}")
    return 0
