"""``trainer optimize``: Optuna search over a preset's hyperparameters, pruned on validation.

Each trial trains one agent with sampled hyperparameters and reports its validation reward at
every evaluation; Optuna's median pruner stops trials that fall behind. The study lives in
``--storage`` (a SQLite file by default; a PostgreSQL URL lets several machines share one
study, as rl-baselines3-zoo does). The best trial's parameters become a new preset YAML.
"""

from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
import yaml

from tbmsim.config import SiteConfig
from tbmsim.evaluation import TRAIN_SEED_BASE
from trainer.presets import PRESETS_DIR, Preset, PresetError, build_preset
from trainer.training import TrainerError, TrainRequest, train_agent

__all__ = ["OptimizeRequest", "report", "run_study", "sample_params"]

# Network shapes the search picks from (names keep the storage readable).
NET_ARCHS: dict[str, list[int]] = {
    "small": [64, 64],
    "medium": [256, 256],
    "large": [400, 300],
    "deep": [256, 256, 256],
}


@dataclass
class OptimizeRequest:
    """One ``trainer optimize`` invocation, parsed and validated."""

    preset: Preset
    """The preset whose hyperparameters are searched (the rest stays as it is)."""
    preset_name: str
    """Its name; the default output preset is called after the study."""
    site: SiteConfig
    """The site trials train and validate on."""
    storage: str
    """Optuna storage URL."""
    study: str
    """Study name in the storage (resumed when it exists)."""
    trials: int
    """Trials to run in this invocation."""
    jobs: int = 1
    """Trials run in parallel threads."""
    output: Path | None = None
    """Where to write the best preset (default ``trainer/presets/<study>.yaml``)."""
    quiet: bool = False
    """No per-trial lines."""
    command: list[str] = field(default_factory=list)
    """The exact command line, recorded in the written preset."""
    fixed: frozenset[str] = frozenset()
    """Preset fields given with ``--set``: kept as given, not searched."""


def sample_params(
    trial: optuna.Trial, algorithm: str, fixed: frozenset[str] = frozenset()
) -> dict[str, Any]:
    """Preset fields for one trial (only those the algorithm takes, none of the ``fixed``)."""
    params: dict[str, Any] = {}

    def pick(name: str, suggest, *args, **kwargs) -> Any:
        if name not in fixed:
            params[name] = suggest(name, *args, **kwargs)
        return params.get(name)

    pick("learning_rate", trial.suggest_float, 1e-5, 1e-3, log=True)
    pick("gamma", trial.suggest_float, 0.9, 0.9999)
    if "net_arch" not in fixed:
        params["net_arch"] = NET_ARCHS[trial.suggest_categorical("net_arch", list(NET_ARCHS))]
        if algorithm in ("TD3", "DDPG", "SAC") and "critic_arch" not in fixed:
            params["critic_arch"] = None
    pick("activation", trial.suggest_categorical, ["tanh", "relu"])
    pick("lr_schedule", trial.suggest_categorical, ["constant", "linear"])
    if algorithm in ("TD3", "DDPG", "SAC"):
        pick("batch_size", trial.suggest_categorical, [64, 128, 256, 512])
        pick("tau", trial.suggest_float, 0.001, 0.05, log=True)
        pick("learning_starts", trial.suggest_categorical, [0, 1000, 5000])
    if algorithm in ("TD3", "DDPG"):
        noise = pick("action_noise", trial.suggest_categorical, ["none", "normal"])
        if noise == "normal":
            pick("action_noise_sigma", trial.suggest_float, 0.05, 0.5)
    if algorithm == "TD3":
        pick("policy_delay", trial.suggest_int, 1, 10)
        pick("target_policy_noise", trial.suggest_float, 0.05, 0.5)
        pick("target_noise_clip", trial.suggest_float, 0.1, 0.6)
    if algorithm in ("PPO", "A2C"):
        pick("n_steps", trial.suggest_categorical, [8, 32, 256, 1024, 2048])
        pick("gae_lambda", trial.suggest_float, 0.8, 1.0)
        pick("ent_coef", trial.suggest_float, 1e-8, 0.01, log=True)
    if algorithm == "PPO":
        pick("clip_range", trial.suggest_categorical, [0.1, 0.2, 0.3])
        if "batch_size" not in fixed and "n_steps" in params:
            n_steps = params["n_steps"]
            sizes = [b for b in (32, 64, 128, 256) if b <= n_steps] or [n_steps]
            # One parameter name per rollout length: Optuna needs fixed choices per name.
            params["batch_size"] = trial.suggest_categorical(f"batch_size_{n_steps}", sizes)
    return params


def _trial_preset(base: Preset, params: dict[str, Any]) -> Preset:
    return build_preset({**base.model_dump(), **params}, what="trial preset")


def _objective(request: OptimizeRequest, run_root: Path):
    def objective(trial: optuna.Trial) -> float:
        params = sample_params(trial, request.preset.algorithm, request.fixed)
        preset = _trial_preset(request.preset, params)
        trial.set_user_attr("preset", preset.model_dump())
        seed = TRAIN_SEED_BASE + trial.number
        train_request = TrainRequest(
            preset=preset,
            preset_name=request.study,
            site=request.site,
            out_dir=run_root,
            model_id=f"trial-{trial.number}",
            seeds=[seed],
            command=request.command,
            quiet=True,
        )

        def report_and_continue(timesteps: int, mean_reward: float) -> bool:
            trial.report(mean_reward, step=timesteps)
            return not trial.should_prune()

        run = train_agent(
            train_request, seed, run_root / f"trial-{trial.number}",
            on_evaluation=report_and_continue,
        )
        if trial.should_prune():
            raise optuna.TrialPruned()
        if not request.quiet:
            print(f"trial {trial.number}: validation reward {run.best_reward:.2f}",
                  file=sys.stderr, flush=True)
        return float(run.best_reward)

    return objective


def _open_study(storage: str, study: str, create: bool) -> optuna.Study:
    try:
        if create:
            return optuna.create_study(
                study_name=study,
                storage=storage,
                direction="maximize",
                load_if_exists=True,
                sampler=optuna.samplers.TPESampler(seed=0, n_startup_trials=5),
                pruner=optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=0),
            )
        return optuna.load_study(study_name=study, storage=storage)
    except KeyError:
        raise TrainerError(f"--study: no study {study!r} in {storage}") from None
    except (ValueError, ImportError, optuna.exceptions.OptunaError) as err:
        message = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise TrainerError(f"--storage {storage!r}: {message}") from None
    except Exception as err:  # noqa: BLE001 - SQLAlchemy's errors for an unreachable database
        raise TrainerError(f"--storage {storage!r}: cannot open: {type(err).__name__}") from None


def run_study(request: OptimizeRequest) -> tuple[Path, optuna.trial.FrozenTrial]:
    """Run the trials; write the best parameters as a preset; return its path and the trial."""
    output = request.output or PRESETS_DIR / f"{request.study}.yaml"
    if output.exists():
        # An existing preset is never overwritten.
        raise TrainerError(f"--output: {output} already exists; pick another --output or --study")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = _open_study(request.storage, request.study, create=True)
    with tempfile.TemporaryDirectory(prefix="trainer-optimize-") as run_root:
        study.optimize(
            _objective(request, Path(run_root)),
            n_trials=request.trials,
            n_jobs=request.jobs,
            catch=(),
        )
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not complete:
        raise TrainerError(f"study {request.study!r}: no trial completed (all pruned or failed)")
    best = study.best_trial
    try:
        preset = build_preset(best.user_attrs["preset"], what="best trial preset")
    except (KeyError, PresetError) as err:
        raise TrainerError(
            f"study {request.study!r}: best trial has no usable preset: {err}"
        ) from None
    values = preset.model_dump()
    values["description"] = (
        f"optimize study {request.study!r}, trial {best.number}: validation reward "
        f"{best.value:.2f} (from preset {request.preset_name})"
    )
    header = (
        f"# Written by: {' '.join(request.command)}\n"
        f"# Optuna storage {request.storage}, study {request.study}, trial {best.number}.\n"
    )
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(header + yaml.safe_dump(values, sort_keys=False), encoding="utf-8")
    return output, best


def report(storage: str, study_name: str, top: int = 10) -> str:
    """The study's best completed trials, best first, with their parameters."""
    study = _open_study(storage, study_name, create=False)
    states = {s: sum(1 for t in study.trials if t.state == s) for s in optuna.trial.TrialState}
    complete = sorted(
        (t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE),
        key=lambda t: t.value,
        reverse=True,
    )
    lines = [
        f"study {study_name} in {storage}: {len(study.trials)} trials "
        + ", ".join(f"{s.name.lower()} {n}" for s, n in states.items() if n)
    ]
    for trial in complete[:top]:
        params = ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in trial.params.items()
        )
        lines.append(f"trial {trial.number:>4}  reward {trial.value:9.2f}  {params}")
    if not complete:
        lines.append("no completed trial yet")
    return "\n".join(lines)
