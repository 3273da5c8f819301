"""A planner for entry states: the rollout policy of docs/agent.md, 5.1, made fast.

At a stroke where some cutter's life is 0 (the urgency rule enters) :class:`RolloutPlanner`
lists the candidate plans of :func:`tbmsim.candidates.candidate_plans` (the rule's own first,
then renew the cutters at 0 alone, with every cutter failing within h strokes at mean wear, with
those inside the entry's span, with every cutter below a life level), draws ``futures`` fresh
geologies of ``horizon`` strokes of the site model at once (:func:`tbmsim.rollout.sample_futures`,
from a generator seeded by the planner's seed and the state itself: the same state always gets
the same plan, and no real future is ever seen) and scores each candidate by the mean return of
"candidate now, then the rule" on those same futures (common random numbers), in the compiled
kernel :func:`tbmsim.rollout.urgency_rollout_returns`. The life left after the last stroke is
credited at ``terminal_price`` times each cutter's replacement penalty. A candidate overrules
the rule's plan only when its mean advantage over it exceeds ``margin_se`` standard errors of
the paired per-future differences, so that noise alone does not overrule the rule.

Outside entry states (no cutter at 0) the planner has nothing to decide: the rule does not enter
there and :meth:`RolloutPlanner.decide` returns None at once.

The candidate families are those of the best setting of docs/agent.md, 5.1 on the default
site (horizons 25/50/100/200, span horizons 100/300, life level 0.5), measured in strokes at
mean wear. On another site they scale with the site's own rule: horizons of 0.5, 1, 2 and 4
times its horizon, span horizons of 2 and 6 times (the default site's rule has a horizon of 50,
so there they are the same numbers); a site whose cutters last a few strokes gets families of a
few strokes, not of hundreds that would all renew the same cutters (docs/results.md, "The
planner with every shipped model"). K = 512 futures of H = 100 strokes, terminal price 2 and a
margin of 2 se were chosen on validation seeds among the settings docs/results.md lists
("Choosing the planner's settings on validation seeds").

With ``ground`` (the default since issue 19, item 3) the futures do not start in unknown ground:
the wear of the stroke just bored (the life one stroke before, ``previous``, against the life
now) gives that stroke's cutterhead rotations, hence its penetration, and the futures' walks
start in ground that gives that penetration (:func:`tbmsim.rollout.ground_positions`). The
ground drifts slowly (a walk step is 5% of its range), so it tells how likely blocky breaks
and how fast the wear are in the next strokes: what a planner with foresight exploits, read
from the past alone. Without a previous state (a first request, or every cutter renewed) the
futures start anew as before.

Where the caller knows how many strokes are left to the end of the drive (``strokes_left``:
a request's, or :class:`PlannerPolicy` counting to the episode's end with ``drive_end``), a
drive that ends within the horizon cuts the futures at its end, and the life left then earns no
terminal credit: near breakthrough no cutter is renewed for strokes that will never be bored
(issue 19: +0.036 per episode held out on the default site, docs/results.md, "The end of the
drive"). The end of a drive is known in advance; it is not foresight.

With ``narrow_span`` the plan chosen has its innermost renewals handed to used cutters moved in
from the rest of its span, where that gains (:func:`tbmsim.narrowing.narrow_span`, life priced
at ``terminal_price``): the reward (docs/model.md, 6.1) counts a move at its source, so an
entry forced both near the centre and near the gauge need not pay for the span between them
(docs/results.md, "Narrower spans by inward moves"). The candidates are scored as
replacement-only plans, as before.

With a ``critic`` (a checkpoint's candidate critic over the same rule) and ``critic_entries``
> 0 the rollouts continue with the critic's own policy instead of the rule at their first
``critic_entries`` entries after the candidate's stroke
(:func:`tbmsim.rollout.critic_continuation`): a better base policy. Tried for issue 19, not
the default (docs/results.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from tbmsim.actions import Plan, decode
from tbmsim.candidates import Candidate, CriticRule, candidate_plans
from tbmsim.config import SiteConfig
from tbmsim.narrowing import narrow_span
from tbmsim.policies import UrgencyRule
from tbmsim.rollout import (
    critic_continuation,
    futures_rng,
    last_rotations,
    sample_futures,
    urgency_rollout_returns,
)

__all__ = [
    "DEFAULT_CRITIC_ENTRIES",
    "DEFAULT_FUTURES",
    "DEFAULT_GROUND",
    "DEFAULT_HORIZON",
    "DEFAULT_MARGIN_SE",
    "DEFAULT_NARROW_SPAN",
    "DEFAULT_TERMINAL_PRICE",
    "HORIZON_FACTORS",
    "PlannedCandidate",
    "PlannerDecision",
    "PlannerPolicy",
    "RolloutPlanner",
    "SPAN_HORIZON_FACTORS",
]

# The candidate families' horizons, in multiples of the rule's own horizon: 25/50/100/200 and
# 100/300 strokes on the default site (rule horizon 50), where they were chosen (docs/agent.md,
# 5.1); scaled so on other sites (docs/results.md, "The planner with every shipped model").
HORIZON_FACTORS = (0.5, 1.0, 2.0, 4.0)
SPAN_HORIZON_FACTORS = (2.0, 6.0)
# Chosen on validation seeds (docs/results.md, "Choosing the planner's settings"): the best mean
# gain over the rule of the settings tried there.
DEFAULT_FUTURES = 512
DEFAULT_HORIZON = 100
DEFAULT_TERMINAL_PRICE = 2.0
DEFAULT_MARGIN_SE = 2.0
# Issue 19, item 3 (docs/results.md, "A causal planner that reads the ground"): futures that
# start in the ground the last stroke's wear shows gain +0.05 per episode over fresh ones on 80
# validation seeds; the other changes tried there gained nothing beyond noise.
DEFAULT_GROUND = True
# Issue 19 (docs/results.md, "A better rollout continuation: the model's candidate critic"):
# the rollouts continue with the plain rule (0 entries decided by the model's candidate
# critic). The critic at their first 8 entries gained +0.027 per episode on 80 validation
# seeds and nothing on the held-out ones (25.2% of the oracle's gap against 25.4%).
DEFAULT_CRITIC_ENTRIES = 0
# Issue 19 (docs/results.md, "Narrower spans by inward moves"): the chosen plan's innermost
# renewals handed to used cutters moved in from the rest of its span (tbmsim.narrowing) gained
# +0.162 [+0.134, +0.189] per episode on the 100 held-out seeds, as declared before the run.
DEFAULT_NARROW_SPAN = True


@dataclass(frozen=True)
class PlannedCandidate:
    """One candidate of an entry with its mean advantage over the rule's plan on the sampled
    futures (per episode reward) and the standard error of that mean."""

    candidate: Candidate
    advantage: float
    standard_error: float


@dataclass(frozen=True)
class PlannerDecision:
    """What the planner chose at one entry state, and why."""

    plan: Plan  # the chosen candidate's plan, narrowed by moves where the planner does that
    chosen: int  # index into ``candidates``; 0 is the rule's own plan
    candidates: tuple[PlannedCandidate, ...]

    @property
    def name(self) -> str:
        return self.candidates[self.chosen].candidate.name

    @property
    def narrowed(self) -> bool:
        """True where the plan hands some of the chosen candidate's renewals to cutters moved
        in (:func:`tbmsim.narrowing.narrow_span`)."""
        return self.plan != self.candidates[self.chosen].candidate.plan

    @property
    def overrules_rule(self) -> bool:
        return self.chosen != 0


class RolloutPlanner:
    """The urgency rule improved by one step of policy iteration at its entry states."""

    def __init__(
        self,
        rule: UrgencyRule,
        config: SiteConfig,
        *,
        futures: int = DEFAULT_FUTURES,
        horizon: int = DEFAULT_HORIZON,
        seed: int = 0,
        terminal_price: float = DEFAULT_TERMINAL_PRICE,
        margin_se: float = DEFAULT_MARGIN_SE,
        horizons: Sequence[float] | None = None,
        span_horizons: Sequence[float] | None = None,
        life_levels: Sequence[float] = (0.5,),
        fills: Sequence[tuple[float, float]] = (),
        ground: bool = DEFAULT_GROUND,
        critic: CriticRule | None = None,
        critic_entries: int = DEFAULT_CRITIC_ENTRIES,
        end_horizon: int | None = None,
        end_continuation: bool = False,
        narrow_span: bool = DEFAULT_NARROW_SPAN,
    ) -> None:
        """``horizons``, ``span_horizons``: the candidate families' (None: the rule's horizon
        times ``HORIZON_FACTORS`` and ``SPAN_HORIZON_FACTORS``). ``critic``: a
        :class:`tbmsim.candidates.CriticRule` over this very rule (a
        checkpoint's ``feature_critic``); with ``critic_entries`` > 0 the rollouts continue
        with it instead of the plain rule at their first ``critic_entries`` entries after the
        candidate's stroke (:func:`tbmsim.rollout.urgency_rollout_returns`). ``end_horizon``:
        a drive ending in fewer strokes than this (``decide``'s ``strokes_left``) is planned to
        its end, with no credit for the life left then (None: ``horizon``).
        ``end_continuation``: with ``strokes_left`` the rule that continues the rollouts looks
        no further than the drive's end either (:func:`tbmsim.rollout.urgency_rollout_returns`).
        ``narrow_span``: the chosen plan's innermost renewals are handed to used cutters moved
        in from the rest of its span where that gains (:func:`tbmsim.narrowing.narrow_span`,
        life priced at ``terminal_price``)."""
        if not isinstance(rule, UrgencyRule):
            raise TypeError(
                f"the rollout planner continues with the urgency rule; got {type(rule).__name__}"
            )
        if futures < 2 or horizon < 1:
            raise ValueError("futures must be at least 2 and horizon at least 1")
        if margin_se < 0 or terminal_price < 0:
            raise ValueError("margin_se and terminal_price must be at least 0")
        wear = np.asarray(rule.wear, dtype=np.float64)
        if wear.shape != (config.n_cutters,):
            raise ValueError(
                f"the rule's wear is for {wear.shape[0]} cutters, the site has {config.n_cutters}"
            )
        self.rule = rule
        self.config = config
        self.futures = int(futures)
        self.horizon = int(horizon)
        self.seed = int(seed)
        self.terminal_price = float(terminal_price)
        self.margin_se = float(margin_se)
        if horizons is None:
            horizons = [rule.horizon * k for k in HORIZON_FACTORS]
        if span_horizons is None:
            span_horizons = [rule.horizon * k for k in SPAN_HORIZON_FACTORS]
        self.horizons = tuple(float(h) for h in horizons)
        self.span_horizons = tuple(float(h) for h in span_horizons)
        self.life_levels = tuple(float(v) for v in life_levels)
        self.fills = tuple((float(h), float(f)) for h, f in fills)
        self.ground = bool(ground)
        self.critic_entries = int(critic_entries)
        self.end_horizon = self.horizon if end_horizon is None else int(end_horizon)
        self.end_continuation = bool(end_continuation)
        self.narrow_span = bool(narrow_span)
        if self.end_horizon < 1:
            raise ValueError("end_horizon must be at least 1")
        if self.critic_entries < 0:
            raise ValueError("critic_entries must be at least 0")
        self.critic = None
        self._continuation = None
        if self.critic_entries:
            if critic is None:
                raise ValueError("critic_entries needs a critic to continue with")
            if getattr(critic, "rule", None) != rule:
                raise ValueError("the critic must choose over the planner's own rule")
            self.critic = critic
            self._continuation = critic_continuation(critic, config)
        self.wear = wear
        self._params = {
            "horizon": float(rule.horizon),
            "urgency": float(rule.urgency),
            "span_bonus": float(rule.span_bonus),
        }

    @property
    def name(self) -> str:
        return (
            f"rollout({self.rule.name}, K={self.futures}, H={self.horizon}, "
            f"terminal_price={self.terminal_price:g}, margin_se={self.margin_se:g}, "
            f"seed={self.seed})"
        )

    def describe(self) -> dict[str, object]:
        """The settings, as the service and the benchmark report them. ``end_horizon`` and
        ``end_continuation`` are left out: they act only on a caller's ``strokes_left``, and the
        held-out measurements the service matches by these settings (``trainer
        evaluate-planner``) are played without. ``narrow_span`` is listed only where it is on,
        so that the measurements of the planner without it still match it."""
        settings = {
            "rule": self.rule.name,
            "futures": self.futures,
            "horizon": self.horizon,
            "seed": self.seed,
            "terminal_price": self.terminal_price,
            "margin_se": self.margin_se,
            "horizons": list(self.horizons),
            "span_horizons": list(self.span_horizons),
            "life_levels": list(self.life_levels),
            "fills": [list(pair) for pair in self.fills],
            "ground": self.ground,
            "critic_entries": self.critic_entries,
        }
        if self.narrow_span:
            settings["narrow_span"] = True
        return settings

    def decide(
        self,
        life: np.ndarray,
        rule_plan: Plan | None = None,
        extra: Sequence[tuple[str, Plan]] = (),
        previous: np.ndarray | None = None,
        strokes_left: int | None = None,
    ) -> PlannerDecision | None:
        """The plan for an entry state with every candidate's advantage; None where no cutter is
        at 0 (nothing to decide). ``rule_plan``: the rule's plan for ``life`` when the caller
        has it already; ``extra``: more (name, plan) candidates, such as the model's own plan,
        scored by their replacements together with the cutters at 0 (moves are dropped), and
        left out where they equal an earlier candidate; ``previous``: the life one stroke
        before (the last observation), from which a planner with ``ground`` reads the ground
        being bored (:func:`tbmsim.rollout.last_rotations`) and starts its futures there;
        ``strokes_left``: the strokes left to the end of the drive, this one included, where the
        caller knows it. A drive that ends within the horizon cuts the futures at its end, and
        the life left then is worth nothing (no terminal credit): a cutter renewed for strokes
        the drive will never bore is money spent for nothing."""
        life = np.asarray(life, dtype=np.float64)
        if life.shape != (self.config.n_cutters,):
            raise ValueError(f"life must have {self.config.n_cutters} values")
        if strokes_left is not None and strokes_left < 1:
            raise ValueError(f"strokes_left must be at least 1, got {strokes_left}")
        if life.min() > 0.0:
            return None
        horizon, terminal_price = self.horizon, self.terminal_price
        if strokes_left is not None and strokes_left < self.end_horizon:
            horizon, terminal_price = int(strokes_left), 0.0
        if rule_plan is None:
            rule_plan = self.rule(life)
        candidates = candidate_plans(
            life,
            rule_plan,
            self.wear,
            self.horizons,
            self.span_horizons,
            self.life_levels,
            self.fills,
        )
        if extra:
            candidates = _with_extra(candidates, life, extra)
        if len(candidates) == 1:
            only = PlannedCandidate(candidates[0], 0.0, 0.0)
            return PlannerDecision(self._narrowed(life, rule_plan), 0, (only,))
        masks = np.zeros((len(candidates), self.config.n_cutters), dtype=np.bool_)
        for row, candidate in zip(masks, candidates, strict=True):
            row[list(candidate.plan.replace)] = True
        rotations = None
        if self.ground:
            rotations = last_rotations(self.config, previous, life)
        futures = sample_futures(
            self.config, futures_rng(self.seed, life), self.futures, horizon, rotations
        )
        returns = urgency_rollout_returns(
            life,
            masks,
            futures,
            self._params,
            self.wear,
            self.config,
            terminal_price,
            self._continuation,
            self.critic_entries,
            strokes_left if self.end_continuation else None,
        )
        advantage = returns - returns[0]
        mean = advantage.mean(axis=1)
        se = advantage.std(axis=1, ddof=1) / np.sqrt(self.futures)
        eligible = mean > self.margin_se * se
        eligible[0] = True
        best = int(np.argmax(np.where(eligible, mean, -np.inf)))
        scored = tuple(
            PlannedCandidate(c, float(m), float(e))
            for c, m, e in zip(candidates, mean, se, strict=True)
        )
        return PlannerDecision(self._narrowed(life, candidates[best].plan), best, scored)

    def _narrowed(self, life: np.ndarray, plan: Plan) -> Plan:
        if not self.narrow_span:
            return plan
        return narrow_span(life, plan, self.config, self.terminal_price)

    def __call__(self, observation: np.ndarray) -> Plan:
        """As a ``tbmsim`` policy: the planner's plan at entries, the rule's elsewhere."""
        decision = self.decide(observation)
        return self.rule(observation) if decision is None else decision.plan


def _with_extra(
    candidates: list[Candidate], life: np.ndarray, extra: Sequence[tuple[str, Plan]]
) -> list[Candidate]:
    seen = {tuple(c.plan.replace) for c in candidates}
    zero = set(np.flatnonzero(life <= 0.0).tolist())
    out = list(candidates)
    for name, plan in extra:
        replace = tuple(sorted(zero | set(plan.replace)))
        if replace not in seen:
            seen.add(replace)
            out.append(Candidate(name, Plan.from_sorted(replace)))
    return out


class PlannerPolicy:
    """A policy that plans at entry states and follows ``elsewhere`` on every other stroke:
    what the service answers with ``"planner": "rollout"`` (the model's plan where no cutter is
    at 0, the planner's where one is). Counts its decisions for a report."""

    def __init__(
        self,
        planner: RolloutPlanner,
        elsewhere: Callable[[np.ndarray], Plan | np.ndarray],
        name: str | None = None,
        *,
        offer_elsewhere: bool = False,
        drive_end: bool = False,
    ) -> None:
        """``offer_elsewhere``: at an entry, ``elsewhere``'s own plan is one more candidate
        (named "model"), as the service offers the model's plan. ``drive_end``: the planner is
        told the strokes left to the episode's end (``strokes_per_episode`` of the site, counted
        from ``reset``), as the service's planner is by a request's ``strokes_left``; the end of
        a drive is known in advance, not foresight."""
        self.planner = planner
        self.elsewhere = elsewhere
        self.offer_elsewhere = bool(offer_elsewhere)
        self.drive_end = bool(drive_end)
        self._stroke = 0
        self.name = name or planner.name
        self.decisions = 0
        self.overruled = 0
        self.seconds: list[float] = []  # per decision
        self._previous: np.ndarray | None = None

    def reset(self) -> None:
        self._previous = None
        self._stroke = 0
        reset = getattr(self.elsewhere, "reset", None)
        if reset is not None:
            reset()

    def __call__(self, observation: np.ndarray) -> Plan | np.ndarray:
        start = time.perf_counter()
        previous = self._previous
        self._previous = np.array(observation, dtype=np.float64)
        stroke = self._stroke
        self._stroke += 1
        if np.min(observation) > 0.0:
            return self.elsewhere(observation)
        extra: tuple[tuple[str, Plan], ...] = ()
        if self.offer_elsewhere:
            own = self.elsewhere(observation)
            if not isinstance(own, Plan):
                own = decode(np.asarray(own), self.planner.config.n_cutters)
            extra = (("model", own),)
        strokes_left = None
        if self.drive_end:
            strokes_left = max(1, self.planner.config.strokes_per_episode - stroke)
        decision = self.planner.decide(
            observation, extra=extra, previous=previous, strokes_left=strokes_left
        )
        assert decision is not None  # a cutter is at 0
        self.seconds.append(time.perf_counter() - start)
        self.decisions += 1
        self.overruled += decision.overrules_rule
        return decision.plan
