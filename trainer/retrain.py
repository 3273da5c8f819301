"""``trainer retrain``: a model continued on its site (or a calibrated one) with the site's
operator feedback, then compared with its parent.

How it continues depends on what made the model:

- a site-recipe model (the shipped ones; its manifest has ``recipe``) runs the recipe's stages
  again from the parent's weights, with the operators' performed plans as demonstrations where
  they score at least the rule's plan, and every feedback stroke in the TD3 critic's data
  (:mod:`trainer.recipe.continuation`);
- a Stable-Baselines3 off-policy model (TD3, DDPG, SAC) gets the feedback strokes in its replay
  buffer, then more training steps of its own preset;
- a Stable-Baselines3 on-policy model (PPO, A2C) has no replay buffer: its policy first clones
  the operators' plans that score at least the rule's (maximum likelihood of their actions),
  then trains more steps of its own preset.

Either way the new model is evaluated paired against the parent on held-out seeds of the site
(``versus_parent`` in its manifest's ``retrain``), and ``--promote`` makes it ``models/DEFAULT``
only when that paired 95% interval is not below 0.

The feedback comes in the service's export format (:data:`tbmsim.feedback.EXPORT_COLUMNS`):
the JSON lines of ``GET /feedback/export?format=jsonl`` saved to a file, or the same rows read
straight from the service's database by a small SQL reader here (not the service's ORM). Each
accepted or modified recommendation is one transition:

- state: the cutter life the recommendation was made for (``cutter_life``);
- action: the plan the operator performed, in the paper's flat encoding (the recommended plan,
  ``replace`` and ``move``, when ``accepted``; ``performed_replace`` and ``performed_move`` when
  ``modified``);
- reward: ``tbmsim.reward`` of that plan (``tbmsim.actions.apply_plan``), the bearing check on
  the ``blocky_broken`` cutters the request reported;
- next state: the machine's next stroke as the service stored it (the lives reported at
  ``stroke + 1`` of the same ``tbm_id``: every stored stroke from a database, the exported rows'
  own from a file), where there is one that can follow the plan; else one simulated stroke of
  wear on the state after the plan, from a geology seeded by ``--seed`` and the row's id;
- done: False (a drive does not end at a cutter change).

Only the decision in force on a recommendation counts: a row that a later correction supersedes
(its ``corrects``) is skipped. Rejected rows say nothing about what was done and are not used.
"""

from __future__ import annotations

import json
import os
import re
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from sqlalchemy import JSON, DateTime, Float, Integer, String, column, create_engine, select, table
from sqlalchemy.engine import Connection, Engine, make_url
from sqlalchemy.exc import ArgumentError, SQLAlchemyError

from tbmsim.actions import Plan, PlanError, apply_plan, encode, plan_from_json
from tbmsim.checkpoint import (
    MODEL_ID_PATTERN,
    Checkpoint,
    PairedDifference,
    ParentComparison,
    RetrainSummary,
    load_checkpoint,
    write_manifest,
)
from tbmsim.config import SiteConfig, site_digest
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE
from tbmsim.evaluation import evaluate as evaluate_policy
from tbmsim.feedback import EXPORT_COLUMNS, OPTIONAL_COLUMNS
from tbmsim.geology import generate_geology
from tbmsim.policies import UrgencyRule, load_rule_settings, make_rule
from tbmsim.reward import bearing_failure, reward
from trainer.agents import rebuild_sb3_model
from trainer.evaluate import CheckpointPolicy, evaluate_checkpoint, store_evaluation
from trainer.presets import OFF_POLICY, apply_overrides, build_preset, load_preset
from trainer.recipe.continuation import OperatorStrokes, score_operator_plans
from trainer.recipe.preset import RecipePreset
from trainer.training import (
    TrainerError,
    TrainRequest,
    prepare_run_folder,
    train_agent,
    write_run_files,
)

__all__ = [
    "FeedbackTransition",
    "RetrainRequest",
    "compare_with_parent",
    "feedback_rows",
    "load_feedback_transitions",
    "promote",
    "retrain",
    "versus_parent_figures",
    "transitions_from_rows",
]


@dataclass
class RetrainRequest:
    """One ``trainer retrain`` invocation, parsed."""

    parent: Checkpoint
    """The model to continue."""
    feedback: str
    """A JSONL file of ``GET /feedback/export``, or the service's database URL (SQLAlchemy)."""
    timesteps: int | None = None
    """SB3 models: simulation steps after the feedback is in the replay buffer (default
    10,000); a recipe model sizes its stages by its recipe instead."""
    eval_every: int | None = None
    """Validate every this many steps (default: the parent preset's)."""
    eval_episodes: int | None = None
    """Validation episodes (default: the parent preset's)."""
    seed: int = 0
    """Seed of the training and of the simulated next strokes."""
    only_model: bool = False
    """Use only feedback on recommendations this model made."""
    site: SiteConfig | None = None
    """The site to continue on (``--site``, e.g. ``trainer calibrate``'s); default the
    model's own. The new model's manifest names it."""
    out_dir: Path = Path("models")
    """Parent folder of the new model's run folder."""
    model_id: str | None = None
    """New model id (default ``PARENT-rN``)."""
    quiet: bool = False
    """No progress bar or log lines."""
    test_episodes: int = 0
    """Held-out episodes for the final comparisons, with the rules and with the parent."""
    command: list[str] = field(default_factory=list)
    """The exact command line."""
    site_file: str | None = None
    """The ``--site`` file, named in the new model's manifest."""
    max_minutes: float | None = None
    """Wall-time bound of the training (the recipe's stages, or the SB3 steps); the held-out
    comparisons are never cut short."""
    overrides: list[str] = field(default_factory=list)
    """``--set KEY=VALUE`` on the parent's recipe or preset."""


@dataclass
class FeedbackTransition:
    feedback_id: int
    recommendation_id: str
    decision: str
    observation: np.ndarray
    action: np.ndarray
    reward: float
    next_observation: np.ndarray
    measured_next: bool = False
    """The next state is the machine's next stored stroke (else one simulated stroke)."""
    life: np.ndarray | None = None
    """The cutter lives the recommendation was made for."""
    plan: Plan | None = None
    """The plan performed."""
    next_life: np.ndarray | None = None
    """The cutter lives of the next state."""


T = TypeVar("T")

# Minibatch steps of maximum likelihood on the operators' kept plans before an on-policy agent
# trains on: enough for a small policy to take up a few hundred plans, few enough not to wipe
# out what the agent learned from its own episodes.
DEMONSTRATION_STEPS = 300

# The service's two tables, as far as the export and `trainer calibrate` read them: a Core
# description of the columns (their names are the service's contract, app/db/models.py), not
# the service's ORM.
RECOMMENDATIONS = table(
    "recommendations",
    column("id", String),
    column("created_at", DateTime),
    column("tbm_id", String),
    column("stroke", Integer),
    column("model_id", String),
    column("algorithm", String),
    column("cutter_life", JSON),
    column("blocky_broken", JSON),
    column("replace", JSON),
    column("move", JSON),
    column("estimated_reward", Float),
    column("do_nothing_reward", Float),
    column("q_value", Float),
    column("baseline", JSON),
    column("penetration", Float),
    column("thrust", Float),
)
FEEDBACK = table(
    "feedback",
    column("id", Integer),
    column("recommendation_id", String),
    column("decision", String),
    column("performed", JSON),
    column("operator", String),
    column("comment", String),
    column("created_at", DateTime),
    column("corrects", Integer),
)


def _utc_iso(moment: datetime | str) -> str:
    # SQLite keeps no time zone; the service writes UTC (app/db/models.py, UTCDateTime).
    if isinstance(moment, str):
        return moment
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=UTC)
    return moment.astimezone(UTC).isoformat()


def open_service_database(url: str) -> Engine:
    """An engine on the service's database URL; a URL that is not one, or a SQLite file that
    does not exist, is a :class:`TrainerError` (SQLite would silently create an empty one)."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise TrainerError(f"--feedback: {url!r} is not a database URL") from None
    # SQLite would silently create an empty file; a wrong path is a user error.
    file_based = parsed.drivername.startswith("sqlite") and parsed.database not in (
        None, "", ":memory:"
    )
    if file_based and not Path(parsed.database).is_file():
        raise TrainerError(f"--feedback: no SQLite database at {parsed.database}")
    try:
        return create_engine(parsed)
    except (ArgumentError, ImportError) as err:
        raise TrainerError(f"--feedback: cannot use {parsed.drivername}: {err}") from None


def read_service_database(
    url: str,
    read: Callable[[Connection], T],
    what: str,
    error: type[TrainerError] = TrainerError,
) -> T:
    """``read`` on a connection to the service's database; a database error is ``error``
    in one line, "--feedback: cannot read WHAT: ..."."""
    engine = open_service_database(url)
    try:
        with engine.connect() as conn:
            return read(conn)
    except SQLAlchemyError as err:
        first = str(err).splitlines()[0]
        raise error(f"--feedback: cannot read {what}: {first}") from None
    finally:
        engine.dispose()


def _database_rows(url: str) -> list[dict[str, Any]]:
    """The export rows of the service's database, oldest feedback first."""
    r, f = RECOMMENDATIONS.c, FEEDBACK.c
    query = (
        select(
            f.id, f.created_at, f.decision, f.operator, f.comment, f.performed, f.corrects,
            r.id.label("rec_id"), r.created_at.label("rec_created_at"), r.tbm_id, r.stroke,
            r.model_id, r.algorithm, r.cutter_life, r.blocky_broken, r.replace, r.move,
            r.estimated_reward, r.do_nothing_reward, r.q_value, r.baseline,
        )
        .join_from(FEEDBACK, RECOMMENDATIONS, f.recommendation_id == r.id)
        .order_by(f.id)
    )
    rows = read_service_database(url, lambda conn: conn.execute(query).mappings().all(),
                                 "feedback")
    out = []
    for row in rows:
        performed = row["performed"] if isinstance(row["performed"], dict) else None
        baseline = row["baseline"] if isinstance(row["baseline"], dict) else {}
        out.append({
            "feedback_id": row["id"],
            "feedback_created_at": _utc_iso(row["created_at"]),
            "decision": row["decision"],
            "operator": row["operator"],
            "comment": row["comment"],
            "recommendation_id": row["rec_id"],
            "recommendation_created_at": _utc_iso(row["rec_created_at"]),
            "tbm_id": row["tbm_id"],
            "stroke": row["stroke"],
            "model_id": row["model_id"],
            "algorithm": row["algorithm"],
            "cutter_life": row["cutter_life"],
            "blocky_broken": row["blocky_broken"],
            "replace": row["replace"],
            "move": row["move"],
            "performed_replace": None if performed is None else performed.get("replace"),
            "performed_move": None if performed is None else performed.get("move"),
            "estimated_reward": row["estimated_reward"],
            "do_nothing_reward": row["do_nothing_reward"],
            "q_value": row["q_value"],
            "baseline_replace": baseline.get("replace"),
            "baseline_move": baseline.get("move"),
            "baseline_reward": baseline.get("estimated_reward"),
            "corrects": row["corrects"],
        })
    return out


def _jsonl_rows(path: Path) -> Iterator[dict[str, Any]]:
    """The rows of a saved ``GET /feedback/export?format=jsonl``; a line that is not one is a
    :class:`TrainerError` naming the line."""
    try:
        handle = path.open(encoding="utf-8")
    except OSError as err:
        raise TrainerError(f"--feedback: cannot read {path}: {err}") from None
    with handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                raise TrainerError(f"--feedback: {path} line {number}: not JSON: {err}") from None
            if not isinstance(row, dict):
                raise TrainerError(f"--feedback: {path} line {number}: not a JSON object")
            missing = [
                name for name in EXPORT_COLUMNS if name not in row and name not in OPTIONAL_COLUMNS
            ]
            if missing:
                raise TrainerError(
                    f"--feedback: {path} line {number}: not a feedback export row (no "
                    f"{', '.join(missing)})"
                )
            for name in OPTIONAL_COLUMNS:
                row.setdefault(name, None)
            yield row


def _database_lives(url: str, tbm_ids: set[str]) -> dict[StrokeKey, list[float]]:
    """The lives every stored stroke of these machines reported (feedback or not)."""
    if not tbm_ids:
        return {}
    r = RECOMMENDATIONS.c
    query = select(r.tbm_id, r.stroke, r.cutter_life).where(
        r.tbm_id.in_(sorted(tbm_ids)), r.stroke.is_not(None)
    )
    return read_service_database(
        url,
        lambda conn: {(t, int(k)): life for t, k, life in conn.execute(query)},
        "the strokes",
    )


def stroke_lives(source: str, rows: list[dict[str, Any]]) -> dict[StrokeKey, list[float]]:
    """What each stored (tbm_id, stroke) reported: from the database every stroke of the
    machines in ``rows``; from an export file the rows' own."""
    if "://" in source:
        return _database_lives(source, {row["tbm_id"] for row in rows if row["tbm_id"]})
    return reported_lives(rows)


def feedback_rows(source: str) -> list[dict[str, Any]]:
    """The export rows of ``source``: a JSONL file of ``GET /feedback/export``, or a database
    URL of the service (anything with ``://``)."""
    if "://" in source:
        return _database_rows(source)
    path = Path(source)
    if not path.is_file():
        raise TrainerError(
            f"--feedback: {source!r} is not a database URL, nor a JSONL file of GET "
            "/feedback/export"
        )
    return list(_jsonl_rows(path))


def _performed_plan(row: dict[str, Any]):
    if row["decision"] == "accepted":
        return plan_from_json({"replace": row["replace"], "move": row["move"]}, "recommendation")
    if row["performed_replace"] is None and row["performed_move"] is None:
        return None
    return plan_from_json(
        {"replace": row["performed_replace"] or [], "move": row["performed_move"] or []},
        "performed",
    )


StrokeKey = tuple[str, int]


def reported_lives(rows: list[dict[str, Any]]) -> dict[StrokeKey, list[float]]:
    """The lives each (tbm_id, stroke) of the rows reported: where the export is all there is,
    the next stroke's state is known where that stroke has feedback too."""
    return {
        (row["tbm_id"], int(row["stroke"])): row["cutter_life"]
        for row in rows
        if row.get("tbm_id") is not None and row.get("stroke") is not None
    }


def _measured_next(
    row: dict[str, Any], after_plan: np.ndarray, lives: dict[StrokeKey, list[float]]
) -> np.ndarray | None:
    """The machine's next stored stroke's lives, where it has one that can follow this stroke
    (as many cutters, none with more life than the plan left it)."""
    if row.get("tbm_id") is None or row.get("stroke") is None:
        return None
    following = lives.get((row["tbm_id"], int(row["stroke"]) + 1))
    if following is None:
        return None
    try:
        measured = np.asarray(following, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if measured.shape != after_plan.shape or np.any(measured > after_plan + 1e-6):
        return None
    return measured


def transitions_from_rows(
    checkpoint: Checkpoint,
    rows: list[dict[str, Any]],
    seed: int = 0,
    only_model: bool = False,
    lives: dict[StrokeKey, list[float]] | None = None,
    site: SiteConfig | None = None,
) -> tuple[list[FeedbackTransition], Counter[str]]:
    """The usable transitions of export rows and, per reason, how many rows were skipped.

    Only the decision in force on a recommendation is used: a row that a later row corrects
    (``corrects``) is skipped. The next state is the machine's next stroke as stored
    (``lives``: (tbm_id, stroke) -> reported lives, default :func:`reported_lives` of the
    rows) where there is one that can follow, else one simulated stroke."""
    # The simulated next strokes wear as the site retrained on (``--site``), else the model's.
    site = site or checkpoint.site_config
    n = checkpoint.n_cutters
    skipped: Counter[str] = Counter()
    transitions: list[FeedbackTransition] = []
    wear_per_rotation = site.rolling_distances / site.cutter_life
    lives = reported_lives(rows) if lives is None else lives
    superseded = {row.get("corrects") for row in rows} - {None}
    for row in rows:
        if only_model and row["model_id"] != checkpoint.model_id:
            continue
        if row["feedback_id"] in superseded:
            skipped["superseded by a correction"] += 1
            continue
        decision = row["decision"]
        if decision == "rejected":
            skipped["rejected"] += 1
            continue
        if decision not in ("accepted", "modified"):
            skipped[f"decision {decision!r} is not accepted, modified or rejected"] += 1
            continue
        try:
            life = np.asarray(row["cutter_life"], dtype=np.float64)
        except (TypeError, ValueError):
            life = np.empty(0)
        if life.ndim != 1 or life.shape[0] != n or not np.all((life >= 0) & (life <= 1)):
            skipped[f"cutter_life is not {n} values in [0, 1]"] += 1
            continue
        try:
            plan = _performed_plan(row)
            if plan is None:
                skipped["modified without a performed plan"] += 1
                continue
            action = encode(plan, n)
        except PlanError as err:
            skipped[f"invalid plan ({err.field}: {err.rule})"] += 1
            continue
        rng = np.random.default_rng([seed, int(row["feedback_id"])])
        geology = generate_geology(site, rng)
        stroke = (row["stroke"] or 0) % len(geology)
        outcome = apply_plan(life, plan)
        if site.bearing_check_mode == "paper":
            failed = bearing_failure(outcome.state, row["blocky_broken"] or [])
        else:
            failed = bearing_failure(outcome.state, geology.blocky_broken[stroke])
        r = reward(outcome.state, outcome.replaced, outcome.moved, failed, site)
        next_life = _measured_next(row, outcome.state, lives)
        measured = next_life is not None
        if next_life is None:
            rotations = site.stroke_length / (geology.penetration[stroke] / 1000.0)
            next_life = np.maximum(outcome.state - rotations * wear_per_rotation, 0.0)
            next_life[geology.blocky_broken[stroke]] = 0.0
        transitions.append(
            FeedbackTransition(
                feedback_id=int(row["feedback_id"]),
                recommendation_id=row["recommendation_id"],
                decision=decision,
                observation=checkpoint.observe(life),
                action=action,
                reward=float(r),
                next_observation=checkpoint.observe(next_life, outcome.state),
                measured_next=measured,
                life=life,
                plan=plan,
                next_life=next_life,
            )
        )
    return transitions, skipped


def load_feedback_transitions(
    checkpoint: Checkpoint,
    source: str,
    seed: int = 0,
    only_model: bool = False,
    site: SiteConfig | None = None,
) -> tuple[list[FeedbackTransition], Counter[str]]:
    """The usable transitions of ``source`` (:func:`feedback_rows`, the next states from
    :func:`stroke_lives`) and, per reason, how many rows were skipped."""
    rows = feedback_rows(source)
    return transitions_from_rows(
        checkpoint, rows, seed, only_model, lives=stroke_lives(source, rows), site=site
    )


def _next_model_id(parent: Checkpoint, out_dir: Path) -> str:
    base = re.sub(r"-r\d+$", "", parent.model_id)[:120]
    k = 1
    while (out_dir / f"{base}-r{k}").exists():
        k += 1
    return f"{base}-r{k}"


def retrain(request: RetrainRequest) -> Checkpoint:
    """Continue the parent on the site with the feedback; the new model, evaluated against the
    rules and the parent when ``test_episodes`` > 0."""
    parent = request.parent
    recipe_made = parent.manifest.recipe is not None
    if not recipe_made and not parent.observer.plain:
        raise TrainerError(
            f"retrain: {parent.model_id} observes {', '.join(parent.manifest.observation_features)}"
            " but was not made by the site recipe; retrain continues recipe models and SB3 models "
            "that observe the cutter lives"
        )
    site = request.site or parent.site_config
    if site.n_cutters != parent.n_cutters:
        raise TrainerError(
            f"--site: the site has {site.n_cutters} cutters, model {parent.model_id} "
            f"{parent.n_cutters}; retrain keeps the model's cutterhead"
        )
    model_id = request.model_id or _next_model_id(parent, request.out_dir)
    if not re.fullmatch(MODEL_ID_PATTERN, model_id):
        raise TrainerError(f"--model-id {model_id!r}: must match {MODEL_ID_PATTERN}")
    if (request.out_dir / model_id).exists():
        raise TrainerError(
            f"--out: {request.out_dir / model_id} already exists; pick another --model-id or --out"
        )
    transitions, skipped = load_feedback_transitions(
        parent, request.feedback, seed=request.seed, only_model=request.only_model, site=site
    )
    if not transitions:
        reasons = ", ".join(f"{count} {reason}" for reason, count in skipped.items()) or "no rows"
        raise TrainerError(
            f"--feedback: no usable feedback (accepted or modified with a valid plan) in "
            f"{_source_label(request.feedback)} ({reasons})"
        )
    summary = RetrainSummary(
        parent_model_id=parent.model_id,
        feedback_source=_source_label(request.feedback),
        feedback_ids=[t.feedback_id for t in transitions],
        measured_next_states=sum(t.measured_next for t in transitions),
        site_file=request.site_file,
        site_sha256=site_digest(site),
    )
    if recipe_made:
        checkpoint = _continue_recipe(request, site, model_id, transitions, summary)
    else:
        checkpoint = _continue_sb3(request, site, model_id, transitions, summary)
    _write_feedback_file(checkpoint.path, request.feedback, transitions, skipped)
    if request.test_episodes > 0:
        versus = compare_with_parent(checkpoint, parent, site, request.test_episodes)
        manifest = checkpoint.manifest
        retrained = manifest.retrain.model_copy(update={"versus_parent": versus})
        write_manifest(checkpoint.path, manifest.model_copy(update={"retrain": retrained}))
        checkpoint = load_checkpoint(checkpoint.path)
    return checkpoint


def compare_with_parent(
    checkpoint: Checkpoint,
    parent: Checkpoint,
    site: SiteConfig,
    episodes: int,
    seed: int = TEST_SEED_BASE,
) -> ParentComparison:
    """The new model and its parent, as each is served, on the same held-out episodes of
    ``site``, paired."""
    mine = evaluate_policy(
        CheckpointPolicy(checkpoint), site, episodes=episodes, seed=seed, name=checkpoint.model_id
    )
    theirs = evaluate_policy(
        CheckpointPolicy(parent), site, episodes=episodes, seed=seed, name=parent.model_id
    )
    return ParentComparison(
        parent_model_id=parent.model_id,
        seed=seed,
        episodes=episodes,
        model_mean_reward=mine.reward.mean,
        parent_mean_reward=theirs.reward.mean,
        paired_difference=PairedDifference.between(mine, theirs),
    )


def promote(checkpoint: Checkpoint, models_dir: Path) -> tuple[bool, str]:
    """Make ``checkpoint`` the default of ``models_dir`` (its ``DEFAULT`` file) when its paired
    comparison with the parent is not worse; returns whether it did and one line saying why."""
    retrained = checkpoint.manifest.retrain
    versus = None if retrained is None else retrained.versus_parent
    if versus is None:
        return False, (
            f"not promoted: {checkpoint.model_id} has no comparison with its parent "
            "(--test-episodes 0)"
        )
    figures = versus_parent_figures(versus)
    if not versus.not_worse:
        return False, (
            f"not promoted: {checkpoint.model_id} is {figures}; the 95% interval reaches below 0, "
            f"so {models_dir / 'DEFAULT'} is unchanged"
        )
    default_file = models_dir / "DEFAULT"
    staged = default_file.with_name("DEFAULT.tmp")
    staged.write_text(checkpoint.model_id + "\n", encoding="utf-8")
    os.replace(staged, default_file)
    return True, f"promoted: {default_file} is now {checkpoint.model_id} ({figures})"


def versus_parent_figures(versus: ParentComparison) -> str:
    """The paired comparison with the parent in words: mean [95% interval] and where from."""
    paired = versus.paired_difference
    return (
        f"{paired.mean:+.3f} [{_bound(paired.ci95_low)}, {_bound(paired.ci95_high)}] per episode "
        f"against {versus.parent_model_id} ({versus.model_mean_reward:.2f} vs "
        f"{versus.parent_mean_reward:.2f}) over {versus.episodes} held-out episodes"
    )


def _bound(value: float | None) -> str:
    return "n/a" if value is None else f"{value:+.3f}"


def _operator_strokes(transitions: list[FeedbackTransition]) -> OperatorStrokes:
    return OperatorStrokes(
        feedback_ids=[t.feedback_id for t in transitions],
        lives=np.stack([t.life for t in transitions]),
        plans=[t.plan for t in transitions],
        rewards=np.array([t.reward for t in transitions]),
        next_lives=np.stack([t.next_life for t in transitions]),
    )


def _continue_recipe(
    request: RetrainRequest,
    site: SiteConfig,
    model_id: str,
    transitions: list[FeedbackTransition],
    summary: RetrainSummary,
) -> Checkpoint:
    """The parent's own recipe again on ``site``, started from its weights."""
    from trainer.recipe.run import RecipeRequest, run_recipe

    parent = request.parent
    preset = RecipePreset.model_validate(parent.manifest.recipe)
    if request.overrides:
        preset = apply_overrides(preset, request.overrides)
    sb3_options = (request.timesteps, request.eval_every, request.eval_episodes)
    if any(option is not None for option in sb3_options):
        raise TrainerError(
            "--timesteps, --eval-every and --eval-episodes apply to Stable-Baselines3 models; "
            f"{parent.model_id} is a site-recipe model (size its stages with --set, see "
            "trainer/recipe/preset.py)"
        )
    recipe_request = RecipeRequest(
        preset=preset,
        preset_name=parent.manifest.preset_name,
        site=site,
        out_dir=request.out_dir,
        model_id=model_id,
        seeds=[request.seed],
        command=request.command,
        quiet=request.quiet,
        max_minutes=request.max_minutes,
        test_episodes=request.test_episodes,
        parent=parent,
        operators=_operator_strokes(transitions),
        extra_manifest={
            "parent_model_id": parent.model_id,
            "feedback_rows": len(transitions),
            "retrain": summary,
        },
    )
    checkpoint = run_recipe(recipe_request)
    # Which plans were demonstrations is the run folder's record of the operators' stage.
    scored = json.loads((checkpoint.path / "stages" / "operators.json").read_text())
    kept = [row["feedback_id"] for row in scored if row["kept"]]
    manifest = checkpoint.manifest.model_copy(
        update={"retrain": checkpoint.manifest.retrain.model_copy(
            update={"demonstration_ids": kept})}
    )
    write_manifest(checkpoint.path, manifest)
    return load_checkpoint(checkpoint.path)


def _scoring_rule(parent: Checkpoint, site: SiteConfig) -> UrgencyRule:
    """The urgency rule the operators' plans are scored against: the one tuned for the model's
    site where its manifest carries it, else the repo's; on ``site``'s wear either way."""
    params = None
    if parent.site_rules is not None and "urgency" in parent.site_rules.rules:
        params = dict(parent.site_rules.rules["urgency"].params)
    if params is None:
        params = load_rule_settings().get("urgency", {})
    return make_rule("urgency", site, **params)


def clone_demonstrations(
    model, observations: np.ndarray, actions: np.ndarray, steps: int, seed: int
) -> float:
    """Maximum likelihood of the demonstrated actions under an SB3 on-policy agent's policy
    (minibatches of up to 64, the agent's own optimiser); returns the last step's loss."""
    policy = model.policy
    generator = torch.Generator().manual_seed(seed)
    obs = torch.as_tensor(observations, dtype=torch.float32)
    act = torch.as_tensor(actions, dtype=torch.float32)
    loss = torch.zeros(())
    policy.set_training_mode(True)
    for _ in range(steps):
        batch = torch.randint(len(obs), (min(64, len(obs)),), generator=generator)
        _, log_prob, _ = policy.evaluate_actions(obs[batch], act[batch])
        loss = -log_prob.mean()
        policy.optimizer.zero_grad()
        loss.backward()
        policy.optimizer.step()
    policy.set_training_mode(False)
    return float(loss.detach())


def _continue_sb3(
    request: RetrainRequest,
    site: SiteConfig,
    model_id: str,
    transitions: list[FeedbackTransition],
    summary: RetrainSummary,
) -> Checkpoint:
    """An SB3 agent continued with its own preset on ``site``: off-policy, the feedback strokes
    in its replay buffer first; on-policy, the operators' plans that score at least the rule's
    cloned first."""
    parent = request.parent
    off_policy = parent.algorithm in OFF_POLICY
    timesteps = 10_000 if request.timesteps is None else request.timesteps
    overrides: dict[str, Any] = {"timesteps": timesteps}
    if off_policy:
        # The feedback is in the buffer already: learn from the first step.
        overrides["learning_starts"] = 0
    if request.eval_every is not None:
        overrides["eval_every"] = request.eval_every
    if request.eval_episodes is not None:
        overrides["eval_episodes"] = request.eval_episodes
    preset = build_preset({**parent.manifest.preset, **overrides}, what="retrain preset")
    if request.overrides:
        preset = apply_overrides(preset, request.overrides)
    demonstrations: list[int] = []
    if not off_policy:
        # Scored on the site recipe's futures (trainer/presets/critic-plan.yaml).
        _, recipe = load_preset("critic-plan")
        operators = _operator_strokes(transitions)
        scored = score_operator_plans(
            operators, _scoring_rule(parent, site), site, recipe, seed=request.seed
        )
        demonstrations = [row["feedback_id"] for row in scored if row["kept"]]
        summary = summary.model_copy(update={"demonstration_ids": demonstrations})
    train_request = TrainRequest(
        preset=preset,
        preset_name=parent.manifest.preset_name,
        site=site,
        out_dir=request.out_dir,
        model_id=model_id,
        seeds=[request.seed],
        command=request.command,
        quiet=request.quiet,
        max_minutes=request.max_minutes,
        test_episodes=0,
        parent_model_id=parent.model_id,
        feedback_rows=len(transitions),
        extra_manifest={"retrain": summary},
    )
    folder = prepare_run_folder(train_request)
    write_run_files(train_request, folder)
    env = CutterChangingEnv(config=site)
    rebuilt = {"learning_starts": 0} if off_policy else {}
    model = rebuild_sb3_model(
        parent, env, seed=request.seed, tensorboard_log=str(folder / "tensorboard"), **rebuilt
    )
    if off_policy:
        for t in transitions:
            model.replay_buffer.add(
                t.observation[None], t.next_observation[None], t.action[None],
                np.array([t.reward], dtype=np.float32), np.array([False]), [{}],
            )
    else:
        (folder / "stages").mkdir()
        (folder / "stages" / "operators.json").write_text(json.dumps(scored, indent=1) + "\n")
        chosen = set(demonstrations)
        kept = [t for t in transitions if t.feedback_id in chosen]
        if kept:
            clone_demonstrations(
                model,
                np.stack([t.observation for t in kept]),
                np.stack([t.action for t in kept]),
                DEMONSTRATION_STEPS,
                request.seed,
            )
    run = train_agent(train_request, request.seed, folder, model=model)
    if run.checkpoint is None:
        raise TrainerError("retrain produced no checkpoint (no validation was run)")
    checkpoint = run.checkpoint
    if request.test_episodes > 0:
        comparison = evaluate_checkpoint(checkpoint, episodes=request.test_episodes)
        store_evaluation(checkpoint, comparison, command=request.command)
        checkpoint = load_checkpoint(folder)
    return checkpoint


def _write_feedback_file(
    folder: Path, source: str, transitions: list[FeedbackTransition], skipped: Counter[str]
) -> None:
    (folder / "feedback.json").write_text(
        json.dumps(
            {
                "source": _source_label(source),
                "used": [
                    {"feedback_id": t.feedback_id, "recommendation_id": t.recommendation_id,
                     "decision": t.decision, "reward": t.reward,
                     "next_state": "measured" if t.measured_next else "simulated"}
                    for t in transitions
                ],
                "skipped": dict(skipped),
            },
            indent=1,
        )
        + "\n",
        encoding="utf-8",
    )


def _source_label(source: str) -> str:
    """The feedback source as it may be written down: a database URL without its password."""
    if "://" not in source:
        return source
    return make_url(source).render_as_string(hide_password=True)
