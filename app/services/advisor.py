"""What the service says about one cutterhead state: the model's plan, scored by ``tbmsim``
exactly as the environment would score it, next to the best rule's plan, with safety checks.

The estimated reward of a plan is eq. 4-6 on the state right after it, the bearing-failure term
taken from the cutters that blocky rock broke in the last stroke (docs/model.md, 6.2: "paper"
mode). It is one stroke's reward, not the return: entering the cutterhead always costs now and
pays later, so "the rule scores more on this state" usually means "the rule would wait".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tbmsim.actions import Plan, apply_plan, decode
from tbmsim.checkpoint import Checkpoint, HeldOutEvaluation
from tbmsim.config import SiteConfig
from tbmsim.policies import best_rule, load_best_rule
from tbmsim.reward import bearing_failure, reward

__all__ = [
    "Advice",
    "Advisor",
    "HeldOut",
    "PlanValues",
    "ScoredPlan",
    "held_out_against",
    "held_out_of",
    "score_plan",
]


@dataclass(frozen=True)
class ScoredPlan:
    plan: Plan
    state_after: np.ndarray
    reward: float
    good_after: int
    bearing_failure: bool
    warnings: list[str]

    @property
    def enters(self) -> bool:
        return not self.plan.is_empty


def safety_warnings(
    state_after: np.ndarray,
    blocky_broken: Sequence[int],
    config: SiteConfig,
    good: int | None = None,
) -> list[str]:
    """``good``: the cutters with life left after the plan, when the caller has counted them."""
    warnings = []
    if good is None:
        good = int(np.count_nonzero(state_after > 0))
    if good < config.min_good_cutters:
        warnings.append(
            f"plan leaves {good} good cutters, fewer than t*n = "
            f"{config.good_cutter_threshold:g}*{config.n_cutters} (at least "
            f"{config.min_good_cutters} needed)"
        )
    left_broken = [int(i) for i in blocky_broken if state_after[i] <= 0]
    if left_broken:
        listed = ", ".join(str(i) for i in left_broken)
        warnings.append(
            f"plan leaves cutter(s) {listed}, broken by blocky rock in the last stroke, at "
            "life 0 (bearing failure)"
        )
    return warnings


def score_plan(
    life: np.ndarray, plan: Plan, blocky_broken: Sequence[int], config: SiteConfig
) -> ScoredPlan:
    outcome = apply_plan(life, plan)
    state = outcome.state
    failed = bearing_failure(state, list(blocky_broken))
    value = reward(state, outcome.replaced, outcome.moved, failed, config)
    # Counted once for the answer and the checks.
    good = int(np.count_nonzero(state > 0))
    return ScoredPlan(
        plan=plan,
        state_after=state,
        reward=float(value),
        good_after=good,
        bearing_failure=failed,
        warnings=safety_warnings(state, blocky_broken, config, good),
    )


@dataclass(frozen=True)
class HeldOut:
    """The model's paired difference to a rule on held-out episodes, from its manifest, with
    both mean rewards (what the advisor page shows next to the plan)."""

    rule: str
    episodes: int
    mean: float
    ci95_low: float | None
    ci95_high: float | None
    strokes_per_episode: int
    model_mean: float
    rule_mean: float | None

    def describe(self) -> str:
        interval = (
            ""
            if self.ci95_low is None or self.ci95_high is None
            else f" [{self.ci95_low:+.2f}, {self.ci95_high:+.2f}]"
        )
        return (
            f"on {self.episodes} held-out episodes this model scored {self.mean:+.2f}"
            f"{interval} per episode against {self.rule}"
        )


def held_out_of(evaluation: HeldOutEvaluation | None) -> HeldOut | None:
    """A manifest's held-out comparison in brief (None without one)."""
    if evaluation is None:
        return None
    paired = evaluation.paired_difference
    rule_row = evaluation.best_rule_row
    return HeldOut(
        rule=paired.versus,
        episodes=paired.n,
        mean=paired.mean,
        ci95_low=paired.ci95_low,
        ci95_high=paired.ci95_high,
        strokes_per_episode=evaluation.strokes_per_episode,
        model_mean=evaluation.model.mean_reward,
        rule_mean=None if rule_row is None else rule_row.mean_reward,
    )


def held_out_against(checkpoint: Checkpoint, rule_name: str) -> HeldOut | None:
    """What the manifest's held-out evaluation says about the model against ``rule_name``;
    None when it was not evaluated against that rule (a site's own rule, or no evaluation) or
    has no interval to judge by (fewer than 2 episodes)."""
    held_out = held_out_of(checkpoint.manifest.evaluation)
    if held_out is None or held_out.rule != rule_name or held_out.ci95_low is None:
        return None
    return held_out


@dataclass(frozen=True)
class PlanValues:
    """The model's trained critic on one state: Q of the model's plan, the rule's plan and no
    plan, and the lead the rule's plan needs to be advised (the manifest's ``value_margin``)."""

    model: float
    baseline: float
    do_nothing: float
    value_margin: float


@dataclass(frozen=True)
class Advice:
    model_plan: ScoredPlan
    do_nothing_reward: float
    q_value: float | None
    baseline_policy: str
    baseline: ScoredPlan
    warnings: list[str]
    recommended_source: str
    values: PlanValues | None = None


class Advisor:
    """Scores the model's plan and the best rule's plan for one state."""

    def __init__(self, rule_settings: Path | None = None) -> None:
        """``rule_settings``: a site's own tuned rule settings (a bad file is a ValueError);
        None: the repo's."""
        self._rule_settings = rule_settings
        self._rule = self._build_rule(None)
        # Rules that read site facts (the urgency rule's mean wear) are built once per site.
        self._rules_by_site: dict[str, Any] = {SiteConfig().model_dump_json(): self._rule}
        self._rules_by_config: dict[int, tuple[SiteConfig, Any]] = {}
        # Per checkpoint: whether its feature rule is this advisor's rule for its site.
        self._same_rule: dict[int, tuple[Checkpoint, bool]] = {}

    def _build_rule(self, config: SiteConfig | None) -> Any:
        if self._rule_settings is None:
            return best_rule(config=config)
        return load_best_rule(self._rule_settings, config)

    def rule_for(self, config: SiteConfig | None) -> Any:
        if config is None:
            return self._rule
        # A checkpoint keeps its SiteConfig object, so the same object comes back on every
        # request: found by identity, the site is not serialised again per request.
        known = self._rules_by_config.get(id(config))
        if known is not None and known[0] is config:
            return known[1]
        key = config.model_dump_json()
        rule = self._rules_by_site.get(key)
        if rule is None:
            rule = self._rules_by_site[key] = self._build_rule(config)
        if len(self._rules_by_config) < 64:
            # The config is held here, so its id cannot be reused by another object.
            self._rules_by_config[id(config)] = (config, rule)
        return rule

    def rule_plan(
        self,
        life: np.ndarray,
        previous_after: np.ndarray | None = None,
        config: SiteConfig | None = None,
        rule: Any = None,
    ) -> Plan:
        """The plan of ``rule`` (default: this advisor's rule for ``config``) on a state."""
        if rule is None:
            rule = self.rule_for(config)
        if rule.uses_history:
            # A private copy per call: such a rule keeps the last stroke's state, and requests
            # run concurrently. A rule without memory is frozen and shared as it is.
            rule = rule.model_copy()
            rule.reset()
            if previous_after is not None:
                rule.remember(previous_after)
        plan = rule(life)
        if not isinstance(plan, Plan):
            plan = decode(np.asarray(plan), life.shape[0])
        return plan

    def baseline_for(self, checkpoint: Checkpoint) -> Any:
        """The rule a model is compared with: the best of the rules tuned for its site (its
        manifest's ``site_rules``), else this advisor's rule for the model's site."""
        tuned = checkpoint.baseline_rule
        return tuned if tuned is not None else self.rule_for(checkpoint.site_config)

    def uses_history(self, checkpoint: Checkpoint) -> bool:
        """Whether the model's baseline rule reads the last stroke's wear."""
        return self.baseline_for(checkpoint).uses_history

    def shares_rule(self, checkpoint: Checkpoint) -> bool:
        """True when the checkpoint's feature rule (behind ``rule_plan``/``critic_plan``) is the
        rule this advisor compares with on the checkpoint's site: then one plan of it serves
        the observation and the baseline."""
        known = self._same_rule.get(id(checkpoint))
        if known is not None and known[0] is checkpoint:
            return known[1]
        feature, rule = checkpoint.feature_rule, self.baseline_for(checkpoint)
        same = (
            feature is not None
            and not rule.uses_history
            and type(feature) is type(rule)
            and feature == rule
        )
        if len(self._same_rule) < 64:
            # The checkpoint is held here, so its id cannot be reused by another object.
            self._same_rule[id(checkpoint)] = (checkpoint, same)
        return same

    def advise(
        self,
        checkpoint: Checkpoint,
        life: np.ndarray,
        blocky_broken: Sequence[int],
        previous_after: np.ndarray | None,
    ) -> Advice:
        config = checkpoint.site_config
        rule = self.baseline_for(checkpoint)
        # The rule's plan once per request: it is the baseline, and where the checkpoint
        # observes the same rule (rule_plan, critic_plan) also part of the observation.
        rule_plan = self.rule_plan(life, previous_after, config, rule)
        if self.shares_rule(checkpoint):
            observation = checkpoint.observe(life, previous_after, rule_plan=rule_plan)
        else:
            observation = checkpoint.observe(life, previous_after)
        # The plan of checkpoint.predict's action, from the numpy actor (predict_plan).
        action, decoded = checkpoint.predict_plan(observation)
        warnings: list[str] = []
        outward = [m for m in decoded.moves if m.outward]
        if outward:
            # An outward move changes nothing on the machine (the env only penalises it), so
            # the operator is not asked to do it.
            listed = ", ".join(f"{m.source}->{m.target}" for m in outward)
            warnings.append(
                f"model proposed outward move(s) {listed}, which cannot be done; dropped"
            )
        plan = (
            Plan(decoded.replace, tuple(m for m in decoded.moves if not m.outward))
            if outward
            else decoded
        )
        onto: dict[int, list[int]] = {}
        for m in plan.moves:
            onto.setdefault(m.target, []).append(m.source)
        for target, sources in sorted(onto.items()):
            if len(sources) > 1:
                # Rows run outermost first, so each later move takes the earlier one out again.
                listed = ", ".join(str(i) for i in sorted(sources, reverse=True))
                warnings.append(
                    f"cutters {listed} are all moved onto position {target}; only the last "
                    f"(from {min(sources)}) stays, the others are taken out again"
                )
        # The model's plan is often the rule's, or no plan at all: each distinct plan is
        # scored once.
        scores: dict[Plan, ScoredPlan] = {}

        def score(candidate: Plan) -> ScoredPlan:
            known = scores.get(candidate)
            if known is None:
                known = scores[candidate] = score_plan(life, candidate, blocky_broken, config)
            return known

        scored = score(plan)
        warnings.extend(scored.warnings)
        do_nothing = score(Plan())
        baseline = score(rule_plan)
        values = None
        if checkpoint.advises_by_value:
            q = checkpoint.plan_values(observation, [scored.plan, baseline.plan, Plan()])
            if q is not None and all(math.isfinite(v) for v in q):
                values = PlanValues(q[0], q[1], q[2], float(checkpoint.manifest.value_margin))
                # The recipe's critic learned Q in the plans' canonical encoding, not of the
                # actor's raw output: the served q_value is that of the plan as advised.
                q_value = values.model
            elif q is not None:
                warnings.append("the critic's values are not finite numbers; left out")
        if values is None:
            # Asked only here: for a model with values, Q of the actor's raw output would be
            # computed and then replaced.
            q_value = checkpoint.q_value(observation, action)
        differ = scored.plan != baseline.plan
        # Which plan to advise where the two differ: the critic's values (the discounted
        # return of each plan, then the model's policy) where the model has them; else whole
        # held-out episodes, which say more than this one stroke's reward, which favours
        # whichever plan waits (module docstring).
        held_out = held_out_against(checkpoint, rule.name) if differ else None
        source = "model"
        if scored.warnings and not baseline.warnings:
            source = "baseline"
            warnings.append("the rule-based plan passes the safety checks that this plan fails")
        if held_out is not None and held_out.mean < 0:
            source = "baseline"
            warnings.append(
                f"{held_out.describe()}; where their plans differ the rule's is advised"
            )
        if differ and values is not None:
            lead = values.baseline - values.model
            if lead > values.value_margin:
                source = "baseline"
                warnings.append(
                    f"the critic values the rule-based plan ({rule.name}) at "
                    f"{values.baseline:.3f}, {lead:.3f} more than this plan's {values.model:.3f} "
                    f"(the model's margin: {values.value_margin:g})"
                )
        elif baseline.reward > scored.reward + 1e-12:
            if source == "model" and held_out is not None and held_out.ci95_low > 0:
                warnings.append(
                    f"the rule-based plan ({rule.name}) scores {baseline.reward:.4f} on this "
                    f"stroke, more than this plan's {scored.reward:.4f}, but "
                    f"{held_out.describe()}; this plan is advised"
                )
            else:
                source = "baseline"
                warnings.append(
                    f"the rule-based plan ({rule.name}) scores {baseline.reward:.4f} on this "
                    f"state, more than this plan's {scored.reward:.4f}"
                )
        return Advice(
            model_plan=scored,
            do_nothing_reward=do_nothing.reward,
            q_value=q_value,
            baseline_policy=rule.name,
            baseline=baseline,
            warnings=warnings,
            recommended_source=source,
            values=values,
        )
