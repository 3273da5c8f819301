"""``python -m trainer train`` with the site recipe: from a site YAML to a served model.

Stages, each with a progress bar and one line when it ends, each keeping its output in the run
folder under ``stages/``:

1. ``rules``: every rule kind tuned on training seeds for this site (``tbmsim tune-rules``'s
   grids, scaled to the site's wear); the best is the rule the model is measured against, the
   tuned urgency rule is the base of the candidate plans.
2. ``critic``: candidate plans of the rule's entries scored on sampled futures, a small critic
   regressed on their advantages, its margin chosen on validation seeds.
3. ``actor``: the critic's policy distilled into the TD3 actor (behaviour cloning + DAgger);
   with ``teacher: planner`` the rollout planner's plans at entry states instead.
4. ``values``: the TD3 critic trained for that actor (policy evaluation), and the value lead the
   rule's plan needs to be advised, chosen on validation seeds.
5. ``evaluate``: the saved checkpoint against every tuned rule on held-out seeds, paired, and
   the critic's calibration against Monte-Carlo returns.

``--seeds N`` fits stages 2 and 3 for N seeds and keeps the actor with the best validation.
``trainer retrain`` runs the same stages from a parent model and the site's operator feedback
(:mod:`trainer.recipe.continuation`).
``--max-minutes`` bounds the whole run: each stage gets a share of the time left, stops its
loop when that share is spent and hands on the best it has so far; the evaluation is never cut
short (it is what says whether the model may be trusted).
"""

from __future__ import annotations

import json
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from tbmsim.checkpoint import (
    MODEL_ID_PATTERN,
    Checkpoint,
    Observer,
    RuleSpec,
    ValueCalibration,
    load_checkpoint,
    write_manifest,
)
from tbmsim.config import SiteConfig, save_config
from tbmsim.evaluation import (
    TEST_SEED_BASE,
    TRAIN_SEED_BASE,
    VALIDATION_SEED_BASE,
    evaluate,
    paired_interval,
)
from tbmsim.policies import RULE_KINDS, UrgencyRule, make_rule
from tbmsim.rules_tuning import grid_points, tune_rules, write_rule_settings
from trainer.agents import load_policy_weights, save_checkpoint
from trainer.evaluate import evaluate_checkpoint
from trainer.imitation import Demonstrations
from trainer.recipe.actor import (
    agent_preset,
    distil,
    make_agent,
    recipe_observer,
    teacher_for,
)
from trainer.recipe.continuation import (
    OperatorStrokes,
    operator_demonstrations,
    operator_value_strokes,
    parent_actor_fits,
    parent_critic_state,
    score_operator_plans,
)
from trainer.recipe.critic import (
    CRITIC_FEATURES,
    CandidateFamilies,
    choose_margin,
    critic_policy,
    fit_critic,
    label_episodes,
)
from trainer.recipe.preset import RecipePreset
from trainer.recipe.values import advised_returns, calibrate, drive, fit_values
from trainer.training import TrainerError

__all__ = ["RecipeRequest", "StageClock", "read_tuned_rules", "run_recipe"]

# Seed ranges of the recipe's own episodes; none overlaps another, nor the validation
# (1,000,000+) or held-out (2,000,000+) seeds. An episode is one seed.
CRITIC_SEED_BASE = TRAIN_SEED_BASE + 7_000_000
ACTOR_SEED_BASE = TRAIN_SEED_BASE
VALUE_SEED_BASE = TRAIN_SEED_BASE + 8_000_000
SEEDS_PER_RUN = 100_000
# Held-out episodes on which the critic's value is compared with Monte-Carlo returns.
CALIBRATION_EPISODES = 20
# Shares of the time left that each stage may spend, when --max-minutes bounds the run; the
# critic and actor shares are split between the seeds.
# The value margin that no lead reaches: the model's plan is always advised.
NEVER_OVERRULE = 1.0e9
STAGE_SHARES = {"rules": 0.15, "critic": 0.3, "actor": 0.35, "values": 0.1, "evaluate": 0.1}


@dataclass
class RecipeRequest:
    """One ``trainer train`` run of the site recipe, after the CLI has validated it."""

    preset: RecipePreset
    """The recipe's settings, with ``--set`` overrides applied."""
    preset_name: str
    """Name of the preset file."""
    site: SiteConfig
    """The site the model is made for."""
    out_dir: Path
    """Parent folder of the run folder."""
    model_id: str
    """Name of the run folder and the manifest's model id."""
    seeds: list[int]
    """Stages 2 and 3 run once per seed; the best actor by validation is kept."""
    command: list[str]
    """The exact command line, recorded in the manifest and ``command.txt``."""
    quiet: bool = False
    """No progress bars and no stage lines."""
    max_minutes: float | None = None
    """Wall-time bound of the whole run (the best so far is kept)."""
    test_episodes: int = 100
    """Held-out episodes of the final comparison (0: skip it)."""
    parent: Checkpoint | None = None
    """``trainer retrain``: the model whose weights start the stages (where their shapes fit)."""
    operators: OperatorStrokes | None = None
    """``trainer retrain``: the strokes the site's operators decided, to learn from."""
    extra_manifest: dict[str, Any] = field(default_factory=dict)
    """More manifest fields (``trainer retrain``: the parent and the feedback)."""
    rule_settings: Path | None = None
    """``--rule-settings``: the site's rules as tuned before; stage 1 reads them instead of
    tuning (:func:`read_tuned_rules` checks they were tuned as this run would tune them)."""


@dataclass
class StageClock:
    """Wall time of the run and of each stage, and the deadline of the stage running."""

    max_seconds: float | None
    start: float = field(default_factory=time.monotonic)
    seconds: dict[str, float] = field(default_factory=dict)
    _deadline: float | None = None

    def begin(self, stage: str, share: float, remaining_shares: float) -> None:
        """Start ``stage`` with ``share`` of the time left (the shares of the stages still to
        run, this one included, add up to ``remaining_shares``)."""
        self._stage, self._stage_start = stage, time.monotonic()
        if self.max_seconds is None:
            self._deadline = None
        else:
            left = self.max_seconds - (self._stage_start - self.start)
            self._deadline = self._stage_start + max(0.0, left) * share / remaining_shares

    def elapsed(self) -> float:
        """Wall time since the run started [s]."""
        return time.monotonic() - self.start

    def out_of_time(self) -> bool:
        return self._deadline is not None and time.monotonic() >= self._deadline

    def end(self) -> float:
        spent = time.monotonic() - self._stage_start
        self.seconds[self._stage] = self.seconds.get(self._stage, 0.0) + spent
        return spent


class _Progress:
    """A tqdm bar per stage and one line when it ends (nothing with ``quiet``)."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet

    def bar(self, stage: str, total: int, unit: str):
        from tqdm import tqdm

        return tqdm(
            total=total,
            desc=stage,
            unit=unit,
            disable=self.quiet,
            file=sys.stderr,
            leave=False,
            dynamic_ncols=True,
        )

    def line(self, text: str) -> None:
        if not self.quiet:
            print(text, file=sys.stderr, flush=True)


def _minutes(seconds: float) -> str:
    return f"{int(seconds // 60)}m{int(seconds % 60):02d}s"


def _write_json(path: Path, payload: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")


def _prepare_folder(request: RecipeRequest) -> Path:
    if not re.fullmatch(MODEL_ID_PATTERN, request.model_id):
        raise TrainerError(
            f"--model-id {request.model_id!r}: must match {MODEL_ID_PATTERN} "
            "(letters, digits, '.', '_', '-'; up to 128)"
        )
    folder = request.out_dir / request.model_id
    if folder.exists():
        # Never overwrite a model already stored.
        raise TrainerError(f"--out: {folder} already exists; pick another --model-id or --out")
    folder.mkdir(parents=True)
    config = {
        "preset_name": request.preset_name,
        "preset": request.preset.model_dump(),
        "site": request.site.model_dump(),
    }
    (folder / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
    save_config(request.site, folder / "site.yaml")
    (folder / "command.txt").write_text(" ".join(request.command) + "\n", encoding="utf-8")
    return folder


def read_tuned_rules(path: Path, site: SiteConfig, episodes: int) -> dict[str, dict[str, Any]]:
    """The tuned rules of a ``rule_settings.yaml`` that stage 1 would have written for this
    run: every rule kind, tuned on ``episodes`` training episodes from ``TRAIN_SEED_BASE``, for
    the default site exactly when this run's site is the default (the file keeps no more of its
    site; a recipe model's folder holds the ``site.yaml`` beside it). A TrainerError names what
    does not match: the tuning is skipped only where it would give the same rules."""
    try:
        raw = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise TrainerError(f"--rule-settings: cannot read {path} ({err})") from None
    rules = raw.get("rules") if isinstance(raw, dict) else None
    if not isinstance(rules, dict) or set(rules) != set(RULE_KINDS):
        raise TrainerError(
            f"--rule-settings: {path} must hold tuned settings for every rule kind "
            f"({', '.join(RULE_KINDS)})"
        )
    seeds = raw.get("training_seeds") or {}
    if seeds.get("first") != TRAIN_SEED_BASE or seeds.get("episodes") != episodes:
        raise TrainerError(
            f"--rule-settings: {path} was tuned on training seeds {seeds}; this run tunes on "
            f"{{'first': {TRAIN_SEED_BASE}, 'episodes': {episodes}}} (rule_episodes)"
        )
    if raw.get("site_config_is_default") is not (site == SiteConfig()):
        raise TrainerError(
            f"--rule-settings: {path} was tuned for "
            f"{'the default site' if raw.get('site_config_is_default') else 'another site'}, "
            f"this run's site is {'the default' if site == SiteConfig() else 'not the default'}"
        )
    tuned = {}
    for kind in RULE_KINDS:
        entry = rules[kind]
        if not isinstance(entry, dict) or "train_mean_reward" not in entry:
            raise TrainerError(f"--rule-settings: {path}: {kind} has no train_mean_reward")
        params = dict(entry.get("params") or {})
        try:
            make_rule(kind, site, **params)
        except (TypeError, ValueError) as err:
            raise TrainerError(f"--rule-settings: {path}: {kind}: {err}") from None
        tuned[kind] = {"params": params, "train_mean_reward": float(entry["train_mean_reward"])}
    return tuned


def _stage_rules(
    request: RecipeRequest,
    clock: StageClock,
    progress: _Progress,
    folder: Path,
    tuned_before: dict[str, dict[str, Any]] | None,
):
    preset, site = request.preset, request.site
    out = folder / "stages" / "1-rules"
    out.mkdir(parents=True)
    tuned = tuned_before if tuned_before is not None else _tune(request, clock, progress)
    settings_path = write_rule_settings(
        tuned,
        out / "rule_settings.yaml",
        config=site,
        episodes=preset.rule_episodes,
        seed=TRAIN_SEED_BASE,
        command=" ".join(request.command),
    )
    best_kind = max(tuned, key=lambda kind: tuned[kind]["train_mean_reward"])
    spent = clock.end()
    source = "" if request.rule_settings is None else f", read from {request.rule_settings}"
    progress.line(
        f"stage rules: best {best_kind} {tuned[best_kind]['params']} at "
        f"{tuned[best_kind]['train_mean_reward']:.2f} on {preset.rule_episodes} training "
        f"episodes; urgency {tuned['urgency']['params']}{source} ({_minutes(spent)})"
    )
    return tuned, best_kind, settings_path


def _tune(request: RecipeRequest, clock: StageClock, progress: _Progress):
    preset, site = request.preset, request.site
    total = sum(1 for kind in RULE_KINDS for _ in grid_points(kind, site))
    with progress.bar("1/5 rules", total, "points") as bar:
        return tune_rules(
            site,
            preset.rule_episodes,
            TRAIN_SEED_BASE,
            workers=preset.workers,
            on_point=lambda *_: bar.update(1),
            # A retrained model is compared with its site's best rule: a tuning cut short
            # would make that rule look worse than it is.
            stop=None if request.parent is not None else clock.out_of_time,
        )


@dataclass
class _SeedRun:
    seed: int
    critic: Any
    margin: float
    critic_summary: dict
    model: Any
    observer: Observer
    actor: Any


def _stage_critic(
    request: RecipeRequest,
    clock: StageClock,
    progress: _Progress,
    folder: Path,
    rule: UrgencyRule,
    families: CandidateFamilies,
    seed: int,
) -> tuple[Any, float, dict]:
    preset, site = request.preset, request.site
    first = CRITIC_SEED_BASE + seed * 10_000
    seeds = list(range(first, first + preset.critic_episodes))
    with progress.bar("2/5 critic", len(seeds), "episodes") as bar:
        labels = label_episodes(
            site,
            rule,
            families,
            preset,
            seeds,
            seed=seed,
            on_episode=lambda: bar.update(1),
            stop=clock.out_of_time,
        )
    labelled = time.monotonic()
    start = None
    if request.parent is not None:
        inputs = len(CRITIC_FEATURES) * site.n_cutters
        start = parent_critic_state(request.parent, inputs, families.names, preset.critic_hidden)
    network = fit_critic(
        labels, families.names, preset.critic_steps, seed, preset.critic_hidden, start=start
    )
    margin, tried = choose_margin(
        network,
        families,
        rule,
        site,
        preset.margins,
        VALIDATION_SEED_BASE,
        preset.validation_episodes,
    )
    out = folder / "stages" / "2-critic" / f"seed-{seed}"
    out.mkdir(parents=True)
    torch.save(network.state_dict(), out / "critic.pt")
    chosen = next(row for row in tried if row["margin"] == margin)
    summary = {
        "seed": seed,
        "labelled_episodes": labels.episodes,
        "entry_states": labels.entries,
        "labelled_candidates": len(labels),
        "families": families.names,
        "horizons": list(families.horizons),
        "span_horizons": list(families.span_horizons),
        "life_levels": list(families.life_levels),
        "margin": margin,
        "by_margin": tried,
        "validation_seeds": [VALIDATION_SEED_BASE, preset.validation_episodes],
        "started_from_parent": start is not None,
    }
    spent = clock.end()
    summary["seconds"] = spent
    summary["labelling_seconds"] = labelled - clock._stage_start
    _write_json(out / "summary.json", summary)
    progress.line(
        f"stage critic (seed {seed}): {len(labels)} candidates of {labels.entries} entry "
        f"states; margin {margin:g}: {chosen['minus_rule']['mean']:+.3f} per episode against "
        f"the rule on {preset.validation_episodes} validation episodes ({_minutes(spent)})"
    )
    return network, margin, summary


def _stage_actor(
    request: RecipeRequest,
    clock: StageClock,
    progress: _Progress,
    folder: Path,
    rule: UrgencyRule,
    expert,
    seed: int,
    rule_validation: float,
    demonstrations: Demonstrations | None = None,
):
    preset, site = request.preset, request.site
    # The actor observes the critic's plan (``critic_plan``) whoever teaches it: the served
    # model is the same four blocks either way.
    observer = recipe_observer(site, rule, expert)
    teacher = teacher_for(preset, site, rule, expert)
    model = make_agent(site, preset, observer, seed)
    warm = request.parent is not None and parent_actor_fits(request.parent, site, preset)
    if warm:
        load_policy_weights(model, request.parent)
    validation_seeds = list(
        range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + preset.validation_episodes)
    )
    with progress.bar("3/5 actor", 1 + preset.dagger_rounds, "rounds") as bar:
        run = distil(
            model,
            teacher,
            observer,
            site,
            preset,
            seed=seed,
            first_seed=ACTOR_SEED_BASE + seed * SEEDS_PER_RUN,
            validation_seeds=validation_seeds,
            rule_validation=rule_validation,
            on_round=lambda _row: bar.update(1),
            stop=clock.out_of_time,
            elapsed=clock.elapsed,
            warm=warm,
            extra=demonstrations,
        )
    spent = clock.end()
    out = folder / "stages" / "3-actor" / f"seed-{seed}"
    _write_json(out / "curve.json", run.curve)
    _write_json(
        out / "summary.json",
        {
            "seed": seed,
            "best_validation": run.best_validation,
            "rule_validation": rule_validation,
            "best_round": run.best_round,
            "rounds": len(run.curve),
            "labelled_states": run.labelled_states,
            "strokes": run.strokes,
            "seconds": spent,
            "started_from_parent": warm,
            "teacher": preset.teacher,
            "teacher_name": teacher.name,
            "operator_demonstrations": 0 if demonstrations is None else len(demonstrations),
        },
    )
    progress.line(
        f"stage actor (seed {seed}): best validation {run.best_validation:.2f} "
        f"({run.best_validation - rule_validation:+.3f} against the rule) after round "
        f"{run.best_round} of {len(run.curve) - 1}; {run.strokes} strokes ({_minutes(spent)})"
    )
    return model, observer, run


def _stage_values(
    request: RecipeRequest,
    clock: StageClock,
    progress: _Progress,
    folder: Path,
    best: _SeedRun,
) -> dict:
    preset, site = request.preset, request.site
    out = folder / "stages" / "4-values"
    out.mkdir(parents=True)
    if preset.value_steps == 0:
        clock.end()
        progress.line("stage values: skipped (value_steps=0); the model serves no value")
        return {"trained": False}
    rng = np.random.default_rng(best.seed)
    first = VALUE_SEED_BASE + best.seed * 10_000
    strokes = drive(
        best.model.actor.mu,
        best.observer,
        site,
        list(range(first, first + preset.value_episodes)),
        explore=preset.value_explore,
        rng=rng,
    )
    operator_strokes = 0
    if request.operators is not None and len(request.operators):
        strokes = strokes.join(
            operator_value_strokes(request.operators, best.observer, best.model.actor.mu)
        )
        operator_strokes = len(request.operators)
    chunks = max(1, -(-preset.value_steps // 250))
    with progress.bar("4/5 values", chunks, "chunks") as bar:
        losses = fit_values(
            best.model,
            strokes,
            preset,
            seed=best.seed,
            on_chunk=lambda *_: bar.update(1),
            stop=clock.out_of_time,
        )
    validation_seeds = list(
        range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + preset.validation_episodes)
    )
    margins = sorted({*preset.value_margins, NEVER_OVERRULE})
    returns = advised_returns(best.model, best.observer, site, validation_seeds, margins)
    own = returns[NEVER_OVERRULE]
    tried = [
        {"margin": m, "mean": float(r.mean()), "minus_model": paired_interval(r - own)}
        for m, r in returns.items()
    ]
    # The rule's plan is advised over the model's only at a margin whose advice beat the
    # model's own plans on validation with its 95% interval above 0: a critic that is not
    # sure enough never overrules the model.
    proven = [row for row in tried if row["minus_model"]["low"] > 0]
    value_margin = max(proven, key=lambda row: row["minus_model"]["mean"])["margin"] if proven \
        else NEVER_OVERRULE
    spent = clock.end()
    summary = {
        "trained": True,
        "strokes": len(strokes),
        "operator_strokes": operator_strokes,
        "losses": losses,
        "value_margin": value_margin,
        "advice_validation": tried,
        "seconds": spent,
    }
    _write_json(out / "summary.json", summary)
    progress.line(
        f"stage values: TD3 critic trained on {len(strokes)} strokes, last loss "
        f"{losses[-1]:.4g}; the rule's plan is advised where its value leads by more than "
        f"{value_margin:g} ({_minutes(spent)})"
    )
    return summary


def run_recipe(request: RecipeRequest) -> Checkpoint:
    """Run the five stages and return the saved, evaluated checkpoint."""
    torch.set_num_threads(1)
    tuned_before = None
    if request.rule_settings is not None:
        # Checked before the run folder exists: a file that does not fit leaves nothing behind.
        tuned_before = read_tuned_rules(
            request.rule_settings, request.site, request.preset.rule_episodes
        )
    folder = _prepare_folder(request)
    preset, site = request.preset, request.site
    clock = StageClock(None if request.max_minutes is None else request.max_minutes * 60.0)
    progress = _Progress(request.quiet)
    n_seeds = len(request.seeds)
    shares = dict(STAGE_SHARES)

    def begin(stage: str, share: float) -> None:
        clock.begin(stage, share, sum(shares.values()))

    begin("rules", shares["rules"])
    tuned, best_kind, settings_path = _stage_rules(
        request, clock, progress, folder, tuned_before
    )
    shares.pop("rules")
    rule = make_rule("urgency", site, **tuned["urgency"]["params"])
    families = CandidateFamilies.for_site(preset, site)
    rule_validation = float(
        evaluate(rule, site, preset.validation_episodes, VALIDATION_SEED_BASE).reward.mean
    )
    demonstrations_kept: list[bool] = []
    if request.operators is not None and len(request.operators):
        scored = score_operator_plans(request.operators, rule, site, preset, seed=request.seeds[0])
        demonstrations_kept = [row["kept"] for row in scored]
        _write_json(folder / "stages" / "operators.json", scored)
        differing = [row for row in scored if not row["same_as_rule"]]
        progress.line(
            f"operator plans: {sum(demonstrations_kept)} of {len(scored)} are demonstrations "
            f"for the actor ({len(differing) - sum(row['kept'] for row in differing)} of the "
            f"{len(differing)} that differ from the rule's plan scored less on sampled futures)"
        )
    runs: list[_SeedRun] = []
    for k, seed in enumerate(request.seeds):
        left = n_seeds - k
        begin("critic", shares["critic"] / left)
        network, margin, critic_summary = _stage_critic(
            request, clock, progress, folder, rule, families, seed
        )
        shares["critic"] -= shares["critic"] / left
        expert = critic_policy(network, families, margin, rule)
        begin("actor", shares["actor"] / left)
        demonstrations = None
        if demonstrations_kept:
            demonstrations = operator_demonstrations(
                request.operators, demonstrations_kept, recipe_observer(site, rule, expert)
            )
        model, observer, actor = _stage_actor(
            request, clock, progress, folder, rule, expert, seed, rule_validation,
            demonstrations,
        )
        shares["actor"] -= shares["actor"] / left
        runs.append(_SeedRun(seed, network, margin, critic_summary, model, observer, actor))
    shares.pop("critic")
    shares.pop("actor")
    best = max(runs, key=lambda run: run.actor.best_validation)
    if n_seeds > 1:
        progress.line(
            f"kept seed {best.seed}: validation {best.actor.best_validation:.2f} "
            f"(seeds: {', '.join(f'{r.seed}: {r.actor.best_validation:.2f}' for r in runs)})"
        )
    begin("values", shares.pop("values"))
    values = _stage_values(request, clock, progress, folder, best)
    expert = best.observer.critic
    feature_rule = RuleSpec.of(rule).model_dump()
    rules_document = yaml.safe_load(settings_path.read_text(encoding="utf-8"))
    checkpoint = save_checkpoint(
        best.model,
        folder,
        critic=expert,
        model_id=request.model_id,
        observation_features=list(best.observer.features),
        feature_rule=feature_rule,
        net_arch=list(preset.net_arch),
        critic_arch=list(preset.net_arch),
        activation="relu",
        critic_trained=bool(values.get("trained")),
        site_config=site.model_dump(),
        preset=agent_preset(preset),
        preset_name=request.preset_name,
        recipe=preset.model_dump(),
        site_rules={
            "best": best_kind,
            "training_seeds": rules_document["training_seeds"],
            "rules": tuned,
        },
        value_margin=values.get("value_margin"),
        seeds=list(request.seeds),
        timesteps=int(best.actor.strokes),
        validation={
            "seed": VALIDATION_SEED_BASE,
            "episodes": preset.validation_episodes,
            "mean_reward": best.actor.best_validation,
            "timesteps": int(best.actor.strokes),
            "rule_mean_reward": rule_validation,
            "kept_seed": best.seed,
            "agents": [
                {
                    "seed": r.seed,
                    "best_validation_reward": r.actor.best_validation,
                    "timesteps": int(r.actor.strokes),
                }
                for r in runs
            ],
        },
        stage_seconds=dict(clock.seconds),
        command=list(request.command),
        **request.extra_manifest,
    )
    (folder / "rule_settings.yaml").write_text(
        settings_path.read_text(encoding="utf-8"), encoding="utf-8"
    )
    if request.test_episodes > 0:
        clock.begin("evaluate", 1.0, 1.0)
        checkpoint = _stage_evaluate(request, clock, progress, folder, checkpoint, best)
    return checkpoint


def _stage_evaluate(
    request: RecipeRequest,
    clock: StageClock,
    progress: _Progress,
    folder: Path,
    checkpoint: Checkpoint,
    best: _SeedRun,
) -> Checkpoint:
    comparison = evaluate_checkpoint(
        checkpoint, episodes=request.test_episodes
    )
    calibration = None
    if checkpoint.manifest.critic_trained:
        seeds = list(
            range(TEST_SEED_BASE, TEST_SEED_BASE + min(CALIBRATION_EPISODES, request.test_episodes))
        )
        calibration = calibrate(
            best.model, best.observer, request.site, seeds, request.preset.gamma
        )
    clock.end()
    manifest = checkpoint.manifest.model_copy(
        update={
            "evaluation": comparison.model_copy(update={"command": list(request.command)}),
            "value_calibration": (
                None if calibration is None else ValueCalibration.model_validate(calibration)
            ),
            "stage_seconds": dict(clock.seconds),
        }
    )
    write_manifest(folder, manifest)
    _write_json(
        folder / "stages" / "5-evaluate" / "evaluation.json",
        {"evaluation": comparison.model_dump(mode="json"), "value_calibration": calibration},
    )
    paired = comparison.paired_difference
    progress.line(
        f"stage evaluate: {comparison.model.mean_reward:.2f} against "
        f"{paired.versus}'s {comparison.model.mean_reward - paired.mean:.2f} on "
        f"{comparison.episodes} held-out episodes: {paired.mean:+.3f} "
        f"[{paired.ci95_low:+.3f}, {paired.ci95_high:+.3f}] per episode "
        f"({_minutes(clock.seconds['evaluate'])})"
    )
    return load_checkpoint(folder)
