"""``python -m trainer``: train, evaluate, tune and retrain cutter-changing agents offline.

Each command imports what it needs when it runs (torch, Stable-Baselines3, Optuna, the plots):
``--help`` and a usage error answer at once. No import here dodges a cycle; tests/
test_import_contract.py checks every one of them, in functions too.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tbmsim.cli_types import non_negative_int, positive_float, positive_int

__all__ = ["main"]

DEFAULT_MODELS_DIR = Path("models")


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m trainer",
        description="Offline training of cutter-changing agents (TunnRL-CC) with "
        "Stable-Baselines3.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    train = sub.add_parser("train", help="make a model for a site (the site recipe by default)")
    train.add_argument("--preset", default="critic-plan",
                       help="preset name in trainer/presets/ or a YAML file (default critic-plan, "
                       "the site recipe; cpu-td3, paper-td3, ...: plain Stable-Baselines3)")
    train.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="KEY=VALUE", help="override a preset field (repeatable)")
    train.add_argument("--site", help="site config YAML (default: the docs/model.md defaults)")
    train.add_argument("--seeds", type=positive_int, default=1,
                       help="train N agents (the recipe: N critics and actors) and keep the best "
                       "by validation (default 1)")
    train.add_argument("--seed", type=non_negative_int, default=None,
                       help="first training seed (default tbmsim.evaluation.TRAIN_SEED_BASE)")
    train.add_argument("--timesteps", type=positive_int, help="env steps per agent")
    train.add_argument("--eval-every", type=positive_int, help="validate every N env steps")
    train.add_argument("--eval-episodes", type=positive_int, help="validation episodes")
    train.add_argument("--max-minutes", type=positive_float,
                       help="the recipe: bound the whole run; SB3 presets: stop each agent after "
                       "this wall time (the best so far is kept)")
    train.add_argument("--test-episodes", type=non_negative_int, default=None,
                       help="held-out episodes compared with the rules at the end (0: skip; "
                       "default 100 for the recipe, 20 for SB3 presets)")
    train.add_argument("--rule-settings", type=Path, metavar="FILE",
                       help="the recipe: the site's rules as tuned before (a recipe model's "
                       "rule_settings.yaml for this site, tuned on the preset's rule_episodes) "
                       "instead of tuning them again in stage 1")
    train.add_argument("--out", type=Path, default=DEFAULT_MODELS_DIR,
                       help="parent folder of the run folder (default models/)")
    train.add_argument("--model-id", help="run folder name (default PRESET-UTCSTAMP)")
    train.add_argument("--quiet", action="store_true", help="no progress bar or log lines")

    results = sub.add_parser(
        "results", help="held-out comparison of models and their sites' rules, a table per site"
    )
    results.add_argument("models", nargs="+", help="checkpoint folders or model ids")
    results.add_argument("--episodes", type=positive_int, default=100,
                         help="held-out episodes (default 100)")
    results.add_argument("--seed", type=non_negative_int, default=None,
                         help="first seed (default tbmsim.evaluation.TEST_SEED_BASE)")
    results.add_argument("--out", type=Path, default=None, help="also write the table here")
    results.add_argument(
        "--from-manifests", action="store_true",
        help="table the held-out evaluation each manifest stores (same seeds, same code) "
        "instead of playing the episodes again",
    )

    evaluate = sub.add_parser("evaluate", help="a checkpoint vs the rule-based policies (Table 3)")
    evaluate.add_argument("model", help="checkpoint folder, or a model id under models/")
    evaluate.add_argument("--episodes", type=positive_int, default=100,
                          help="held-out episodes (default 100)")
    evaluate.add_argument("--seed", type=non_negative_int, default=None,
                          help="first seed (default tbmsim.evaluation.TEST_SEED_BASE)")
    evaluate.add_argument("--rule-settings", type=Path, metavar="FILE",
                          help="compare against a site's own tuned rules (tbmsim tune-rules "
                          "--out FILE; default: the repo's, tuned for the default site)")
    evaluate.add_argument("--json", action="store_true", help="print JSON instead of a table")
    evaluate.add_argument("--plot", type=Path, metavar="DIR",
                          help="write a Fig. 11-style episode plot into DIR")
    evaluate.add_argument("--write-manifest", action="store_true",
                          help="store the comparison as the manifest's 'evaluation'")

    planner = sub.add_parser(
        "evaluate-planner",
        help="the service's rollout planner with a model vs its rule and the model alone",
    )
    planner.add_argument("model", help="checkpoint folder, or a model id under models/")
    planner.add_argument("--episodes", type=positive_int, default=100,
                         help="held-out episodes (default 100; at least 2)")
    planner.add_argument("--seed", type=non_negative_int, default=None,
                         help="first seed (default tbmsim.evaluation.TEST_SEED_BASE)")
    planner.add_argument("--workers", type=positive_int, default=1,
                         help="processes playing the seeds (default 1)")
    planner.add_argument("--json", action="store_true", help="print JSON instead of a table")
    planner.add_argument("--write", action="store_true",
                         help="store it as the model folder's planner_evaluation.json, which "
                         "the service reads")

    optimize = sub.add_parser("optimize", help="Optuna search over a preset's hyperparameters")
    optimize.add_argument("--preset", default="cpu-td3", help="preset to start from")
    optimize.add_argument("--set", dest="overrides", action="append", default=[],
                          metavar="KEY=VALUE", help="override a preset field before the search")
    optimize.add_argument("--site", help="site config YAML")
    optimize.add_argument("--storage", default="sqlite:///optuna.db",
                          help="Optuna storage URL (default sqlite:///optuna.db)")
    optimize.add_argument("--study", default=None, help="study name (default optimize-PRESET)")
    optimize.add_argument("--trials", type=positive_int, default=20, help="trials to run")
    optimize.add_argument("--jobs", type=positive_int, default=1, help="parallel trials")
    optimize.add_argument("--timesteps", type=positive_int, help="env steps per trial")
    optimize.add_argument("--eval-every", type=positive_int, help="validate (and prune) every N")
    optimize.add_argument("--eval-episodes", type=positive_int, help="validation episodes")
    optimize.add_argument("--seed", type=non_negative_int, default=0,
                          help="sampler seed (default 0); give each worker of one study its own")
    optimize.add_argument("--output", type=Path,
                          help="preset YAML for the best parameters "
                          "(default trainer/presets/STUDY.yaml; with --report only if given)")
    optimize.add_argument("--report", action="store_true",
                          help="print the study's best trials (and with --output write the best "
                          "preset) and exit")
    optimize.add_argument("--top", type=positive_int, default=10, help="trials in --report")
    optimize.add_argument("--quiet", action="store_true", help="no per-trial lines")

    retrain = sub.add_parser(
        "retrain", help="continue a model on its (calibrated) site with operator feedback"
    )
    retrain.add_argument("model", help="checkpoint folder, or a model id under --out")
    retrain.add_argument("--feedback", required=True, metavar="EXPORT_OR_DB_URL",
                         help="a JSONL file of the service's GET /feedback/export, or the "
                         "service's database URL (SQLAlchemy)")
    retrain.add_argument("--site", help="site YAML to continue on (e.g. trainer calibrate's; "
                         "default: the model's own); the cutter count must be the model's")
    retrain.add_argument("--set", dest="overrides", action="append", default=[],
                         metavar="KEY=VALUE",
                         help="override a field of the parent's recipe or preset (repeatable)")
    retrain.add_argument("--max-minutes", type=positive_float,
                         help="bound the training's wall time (the best so far is kept; the "
                         "held-out comparisons are never cut short)")
    retrain.add_argument("--timesteps", type=positive_int,
                         help="SB3 models: simulation steps after the feedback is loaded "
                         "(default 10000)")
    retrain.add_argument("--eval-every", type=positive_int,
                         help="SB3 models: validate every N env steps")
    retrain.add_argument("--eval-episodes", type=positive_int,
                         help="SB3 models: validation episodes")
    retrain.add_argument("--seed", type=non_negative_int, default=0,
                         help="seed of the training and of the feedback next-stroke geology")
    retrain.add_argument("--only-model", action="store_true",
                         help="use only feedback on this model's own recommendations")
    retrain.add_argument("--test-episodes", type=non_negative_int, default=None,
                         help="held-out episodes compared with the rules and the parent at the "
                         "end (0: skip; default 100 for a recipe model, 20 for SB3 models)")
    retrain.add_argument("--promote", action="store_true",
                         help="make the new model OUT/DEFAULT if its paired 95%% interval "
                         "against the parent is not below 0")
    retrain.add_argument("--out", type=Path, default=DEFAULT_MODELS_DIR,
                         help="parent folder of the new run folder (default models/)")
    retrain.add_argument("--model-id", help="new model id (default PARENT-rN)")
    retrain.add_argument("--quiet", action="store_true", help="no progress bar or log lines")

    calibrate = sub.add_parser(
        "calibrate", help="a site YAML from one TBM's stored stream of strokes"
    )
    calibrate.add_argument("--feedback", required=True, metavar="DB_URL",
                           help="the service's database URL (SQLAlchemy)")
    calibrate.add_argument("--tbm-id", required=True, help="the machine whose strokes to read")
    calibrate.add_argument("--site", help="base site YAML (default: the default site); every "
                           "field but cutter_life and blocky_rate_scale is kept")
    calibrate.add_argument("--out", type=Path, required=True, metavar="SITE.yaml",
                           help="where the calibrated site YAML goes")
    calibrate.add_argument("--min-strokes", type=positive_int, default=100,
                           help="fewest consecutive stroke pairs accepted (default 100)")

    upgrade = sub.add_parser(
        "upgrade-manifest", help="rewrite schema-1 manifests as schema 2 (weights untouched)"
    )
    upgrade.add_argument("models", nargs="+", help="checkpoint folders or model ids")

    from trainer.report.cli import add_report_parser

    add_report_parser(sub)
    return parser


def resolve_model(reference: str, models_dir: Path = DEFAULT_MODELS_DIR):
    """A checkpoint from a folder path or a model id under ``models/``."""
    from tbmsim.checkpoint import CheckpointError, load_checkpoint

    path = Path(reference)
    if not path.is_dir() and (models_dir / reference).is_dir():
        path = models_dir / reference
    if not path.is_dir():
        raise CheckpointError(f"MODEL: {reference!r} is neither a folder nor a model id in "
                              f"{models_dir}/")
    return load_checkpoint(path)


def _load_site(path: str | None):
    from tbmsim.config import SiteConfig, load_config

    return load_config(path) if path else SiteConfig()


def _preset_with_overrides(args: argparse.Namespace):
    from trainer.presets import apply_overrides, load_preset

    name, preset = load_preset(args.preset)
    overrides = list(args.overrides)
    for option, key in (("timesteps", "timesteps"), ("eval_every", "eval_every"),
                        ("eval_episodes", "eval_episodes")):
        value = getattr(args, option, None)
        if value is not None:
            overrides.append(f"{key}={value}")
    return name, apply_overrides(preset, overrides) if overrides else preset


def _command_line(argv: list[str]) -> list[str]:
    return ["python", "-m", "trainer", *argv]


def _run_train(args: argparse.Namespace, argv: list[str]) -> int:
    from tbmsim.evaluation import TRAIN_SEED_BASE
    from trainer.presets import load_preset
    from trainer.recipe.preset import RecipePreset
    from trainer.training import TrainRequest, new_model_id, train

    if isinstance(load_preset(args.preset)[1], RecipePreset):
        return _run_recipe(args, argv)
    if args.rule_settings is not None:
        from trainer.presets import PresetError

        raise PresetError(
            "--rule-settings: applies to the site recipe only (stage 1 of its run)"
        )
    name, preset = _preset_with_overrides(args)
    site = _load_site(args.site)
    if args.test_episodes is None:
        args.test_episodes = 20
    first = TRAIN_SEED_BASE if args.seed is None else args.seed
    request = TrainRequest(
        preset=preset,
        preset_name=name,
        site=site,
        out_dir=args.out,
        model_id=args.model_id or new_model_id(name),
        seeds=list(range(first, first + args.seeds)),
        command=_command_line(argv),
        quiet=args.quiet,
        max_minutes=args.max_minutes,
        test_episodes=args.test_episodes,
    )
    checkpoint = train(request)
    _print_summary(checkpoint)
    return 0


def _run_recipe(args: argparse.Namespace, argv: list[str]) -> int:
    from trainer.presets import PresetError, apply_overrides, load_preset
    from trainer.recipe.run import RecipeRequest, run_recipe
    from trainer.training import new_model_id

    for option in ("timesteps", "eval_every", "eval_episodes"):
        if getattr(args, option) is not None:
            flag = "--" + option.replace("_", "-")
            raise PresetError(
                f"{flag}: applies to Stable-Baselines3 presets only; the recipe "
                f"{args.preset!r} sizes its stages by its own fields (--set, see "
                "trainer/recipe/preset.py)"
            )
    name, preset = load_preset(args.preset)
    if args.overrides:
        preset = apply_overrides(preset, args.overrides)
    first = 0 if args.seed is None else args.seed
    request = RecipeRequest(
        preset=preset,
        preset_name=name,
        site=_load_site(args.site),
        out_dir=args.out,
        model_id=args.model_id or new_model_id(name),
        seeds=list(range(first, first + args.seeds)),
        command=_command_line(argv),
        quiet=args.quiet,
        max_minutes=args.max_minutes,
        test_episodes=100 if args.test_episodes is None else args.test_episodes,
        rule_settings=args.rule_settings,
    )
    checkpoint = run_recipe(request)
    manifest = checkpoint.manifest
    print(f"model {checkpoint.model_id} in {checkpoint.path}")
    stages = ", ".join(f"{stage} {seconds / 60:.1f}" for stage, seconds in
                       manifest.stage_seconds.items())
    print(f"minutes per stage: {stages} (total {sum(manifest.stage_seconds.values()) / 60:.1f})")
    if manifest.evaluation:
        from trainer.evaluate import comparison_table

        print(comparison_table(manifest.evaluation))
    return 0


def _print_summary(checkpoint) -> None:
    validation = checkpoint.manifest.validation
    print(f"model {checkpoint.model_id} in {checkpoint.path}")
    if validation is not None:
        print(f"best validation reward {validation.mean_reward:.2f} "
              f"at step {validation.timesteps} on {validation.episodes} episodes")
    evaluation = checkpoint.manifest.evaluation
    if evaluation:
        from trainer.evaluate import comparison_table

        print(comparison_table(evaluation))


def _run_evaluate(args: argparse.Namespace, argv: list[str]) -> int:
    from tbmsim.evaluation import TEST_SEED_BASE
    from trainer.evaluate import (
        comparison_table,
        evaluate_checkpoint,
        plot_episode,
        store_evaluation,
    )

    checkpoint = resolve_model(args.model)
    seed = TEST_SEED_BASE if args.seed is None else args.seed
    if args.rule_settings is not None:
        from tbmsim.policies import load_best_rule
        from trainer.training import TrainerError

        try:
            load_best_rule(args.rule_settings, checkpoint.site_config)
        except ValueError as err:
            raise TrainerError(f"--rule-settings: {err}") from None
    comparison = evaluate_checkpoint(
        checkpoint, episodes=args.episodes, seed=seed, rule_settings=args.rule_settings
    )
    if args.json:
        print(comparison.model_dump_json(indent=2))
    else:
        print(comparison_table(comparison))
    if args.plot is not None:
        path = plot_episode(checkpoint, args.plot, seed=seed)
        print(f"plot written to {path}", file=sys.stderr)
    if args.write_manifest:
        store_evaluation(checkpoint, comparison, command=_command_line(argv))
        print(f"evaluation stored in {checkpoint.path / 'manifest.json'}", file=sys.stderr)
    return 0


def _run_evaluate_planner(args: argparse.Namespace, argv: list[str]) -> int:
    from tbmsim.evaluation import TEST_SEED_BASE
    from trainer.planner_evaluation import (
        evaluate_planner,
        planner_table,
        store_planner_evaluation,
    )
    checkpoint = resolve_model(args.model)
    seed = TEST_SEED_BASE if args.seed is None else args.seed

    def progress(row: dict) -> None:
        print(
            f"seed {row['seed']}: rule {row['rule']['reward']:.3f} model "
            f"{row['model']['reward']:.3f} planner {row['planner']['reward']:.3f}",
            file=sys.stderr,
            flush=True,
        )

    evaluation = evaluate_planner(
        checkpoint, episodes=args.episodes, seed=seed, workers=args.workers,
        command=_command_line(argv), on_row=progress,
    )
    print(evaluation.model_dump_json(indent=1) if args.json else planner_table(evaluation))
    if args.write:
        path = store_planner_evaluation(checkpoint, evaluation)
        print(f"planner evaluation stored in {path}", file=sys.stderr)
    return 0


def _run_results(args: argparse.Namespace, argv: list[str]) -> int:
    from tbmsim.evaluation import TEST_SEED_BASE
    from trainer.results import ResultsError, results_markdown

    checkpoints = [resolve_model(m) for m in args.models]
    seed = TEST_SEED_BASE if args.seed is None else args.seed
    try:
        table = results_markdown(
            checkpoints, episodes=args.episodes, seed=seed, from_manifests=args.from_manifests
        )
    except ResultsError as err:
        from trainer.training import TrainerError

        raise TrainerError(str(err)) from None
    print(table)
    if args.out is not None:
        # Sections other commands keep in the same file (between "<!-- begin NAME -->" and
        # "<!-- end NAME -->", such as the oracle's) survive a rewrite of the table.
        old = args.out.read_text(encoding="utf-8") if args.out.exists() else ""
        kept = old[old.index("<!-- begin ") :] if "<!-- begin " in old else ""
        text = f"<!-- written by: python -m trainer {' '.join(argv)} -->\n{table}\n"
        args.out.write_text(text + ("\n" + kept if kept else ""), encoding="utf-8")
    return 0


def _run_optimize(args: argparse.Namespace, argv: list[str]) -> int:
    from trainer.optimize import OptimizeRequest, report, run_study, write_report_preset
    from trainer.storage import shown_storage

    name, preset = _preset_with_overrides(args)
    study = args.study or f"optimize-{name}"
    if args.report:
        print(report(args.storage, study, top=args.top))
        if args.output is not None:
            best = write_report_preset(args.storage, study, args.output, _command_line(argv))
            print(f"best trial {best.number} written to {args.output}")
        return 0
    request = OptimizeRequest(
        preset=preset,
        preset_name=name,
        site=_load_site(args.site),
        storage=args.storage,
        study=study,
        trials=args.trials,
        jobs=args.jobs,
        output=args.output,
        quiet=args.quiet,
        command=_command_line(argv),
        fixed=frozenset(text.partition("=")[0].strip() for text in args.overrides),
        seed=args.seed,
    )
    outcome = run_study(request)
    print(f"best trial {outcome.best.number}: validation reward {outcome.best.value:.2f}")
    if outcome.written:
        print(f"best parameters written to {outcome.output}")
    else:
        # Another worker of this study (same machine, same --output) finished first.
        print(f"best parameters not written: {outcome.output} appeared while the trials ran; "
              f"write the study's best with: python -m trainer optimize --report --study {study} "
              f"--storage {shown_storage(args.storage)} --output FILE")
    return 0


def _run_retrain(args: argparse.Namespace, argv: list[str]) -> int:
    from trainer.retrain import RetrainRequest, promote, retrain, versus_parent_figures
    from trainer.training import TrainerError

    # A model id is looked up where the new model goes: a site keeps its line in one folder.
    parent = resolve_model(args.model, args.out)
    test_episodes = args.test_episodes
    if test_episodes is None:
        test_episodes = 100 if parent.manifest.recipe is not None else 20
    if args.promote and test_episodes < 2:
        raise TrainerError(
            "--promote: needs the paired comparison with the parent, so --test-episodes must "
            "be at least 2"
        )
    request = RetrainRequest(
        parent=parent,
        feedback=args.feedback,
        timesteps=args.timesteps,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        seed=args.seed,
        only_model=args.only_model,
        site=_load_site(args.site) if args.site else None,
        site_file=args.site,
        out_dir=args.out,
        model_id=args.model_id,
        quiet=args.quiet,
        test_episodes=test_episodes,
        max_minutes=args.max_minutes,
        overrides=list(args.overrides),
        command=_command_line(argv),
    )
    checkpoint = retrain(request)
    retrained = checkpoint.manifest.retrain
    print(f"used {checkpoint.manifest.feedback_rows} feedback rows "
          f"({retrained.measured_next_states} with the measured next stroke, "
          f"{len(retrained.demonstration_ids)} as demonstrations); parent "
          f"{checkpoint.manifest.parent_model_id}")
    _print_summary(checkpoint)
    versus = retrained.versus_parent
    if versus is not None:
        print(f"model - parent: {versus_parent_figures(versus)}")
    if args.promote:
        _, line = promote(checkpoint, args.out)
        print(line)
    return 0


def _run_calibrate(args: argparse.Namespace, argv: list[str]) -> int:
    from trainer.calibrate import run_calibrate, summary_lines

    calibration = run_calibrate(
        args.feedback, args.tbm_id, _load_site(args.site), args.out, args.min_strokes
    )
    for line in summary_lines(calibration):
        print(line)
    print(f"wrote {args.out}: cutter_life {calibration.site.cutter_life:,.0f} m, "
          f"blocky_rate_scale {calibration.site.blocky_rate_scale}")
    return 0


def _run_upgrade_manifest(args: argparse.Namespace, argv: list[str]) -> int:
    from trainer.evaluate import upgrade_manifest

    for reference in args.models:
        checkpoint = resolve_model(reference)
        changed = upgrade_manifest(checkpoint.path)
        print(f"{checkpoint.path / 'manifest.json'}: "
              f"{'upgraded to schema 2' if changed else 'schema 2 already'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    import torch

    # The machines are shared: one thread each is faster overall on 2 cores.
    torch.set_num_threads(1)
    from tbmsim.checkpoint import CheckpointError
    from tbmsim.config import ConfigError
    from trainer.presets import PresetError
    from trainer.report.cli import run_report
    from trainer.training import TrainerError

    handlers = {"train": _run_train, "evaluate": _run_evaluate,
                "evaluate-planner": _run_evaluate_planner, "optimize": _run_optimize,
                "retrain": _run_retrain, "calibrate": _run_calibrate, "report": run_report,
                "results": _run_results,
                "upgrade-manifest": _run_upgrade_manifest}
    try:
        return handlers[args.command](args, argv)
    except (CheckpointError, ConfigError, PresetError, TrainerError) as err:
        message = " ".join(str(err).split())
        sys.stderr.write(f"python -m trainer {args.command}: error: {message}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"python -m trainer {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
