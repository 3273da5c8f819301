"""Rule-based policies that model today's operator practice.

Each policy is a callable ``observation -> Plan`` with a ``reset()`` called at the start of every
episode (some rules remember the last stroke). The tuned settings of the parametrised rules live
in ``tbmsim/rule_settings.yaml`` (written by ``python -m tbmsim tune-rules``).
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from tbmsim.actions import Move, Plan, apply_plan
from tbmsim.config import SiteConfig
from tbmsim.evaluation import TRAIN_SEED_BASE
from tbmsim.geology import generate_geology
from tbmsim.rollout import urgency_mask

__all__ = [
    "Policy",
    "NeverAct",
    "ReplaceBroken",
    "ThresholdRule",
    "ThresholdMoveRule",
    "WearForecastRule",
    "UrgencyRule",
    "mean_wear_per_stroke",
    "RULE_SETTINGS_PATH",
    "load_rule_settings",
    "rule_policies",
    "best_rule",
    "load_best_rule",
]

RULE_SETTINGS_PATH = Path(str(resources.files("tbmsim") / "rule_settings.yaml"))


@runtime_checkable
class Policy(Protocol):
    """Anything that maps an observed cutter-life vector to a plan (or a raw action vector)."""

    name: str

    def __call__(self, observation: np.ndarray) -> Plan | np.ndarray: ...

    def reset(self) -> None: ...


class _Rule(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    kind: ClassVar[str]

    @property
    def name(self) -> str:
        params = ", ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in self.model_dump().items()
        )
        return f"{self.kind}({params})" if params else self.kind

    #: True when the rule reads the last stroke (feed it with :meth:`remember`).
    uses_history: ClassVar[bool] = False
    #: Fields holding facts of the site (rebuilt by ``for_site``), not tuned parameters.
    site_facts: ClassVar[frozenset[str]] = frozenset()

    def params(self) -> dict[str, Any]:
        """The rule's parameters as :func:`make_rule` takes them (site facts left out)."""
        return {k: v for k, v in self.model_dump().items() if k not in self.site_facts}

    def reset(self) -> None:
        pass

    def remember(self, life_after_last_plan: np.ndarray) -> None:
        """Tell the rule the state right after the plan that was really carried out last
        stroke (a service hands it the machine's previous state; rules without memory ignore
        it)."""


class NeverAct(_Rule):
    """Never enter the cutterhead."""

    kind: ClassVar[str] = "never_act"

    def __call__(self, observation: np.ndarray) -> Plan:
        return Plan()


class ReplaceBroken(_Rule):
    """Replace every broken cutter as soon as it breaks."""

    kind: ClassVar[str] = "replace_broken"

    def __call__(self, observation: np.ndarray) -> Plan:
        return Plan(tuple(np.flatnonzero(np.asarray(observation) <= 0).tolist()))


class ThresholdRule(_Rule):
    """Enter when any cutter is at or below ``x`` or fewer than ``k`` are good, then replace
    every cutter below ``y``. (x=0, y=0.5: "when any cutter hits zero, replace all under half".)"""

    kind: ClassVar[str] = "threshold"
    x: float | None = Field(
        0.0, ge=0, le=1, description="Enter when a cutter's life is at or below x (None: never)."
    )
    k: int = Field(0, ge=0, description="Enter when fewer than k cutters are good.")
    y: float = Field(0.5, gt=0, le=1, description="At an entry replace every cutter below y.")

    def enter(self, life: np.ndarray) -> bool:
        if self.x is not None and life.min() <= self.x:
            return True
        return bool(np.count_nonzero(life > 0) < self.k)

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        if not self.enter(life):
            return Plan()
        return Plan(tuple(np.flatnonzero(life < self.y).tolist()))


class ThresholdMoveRule(ThresholdRule):
    """The threshold rule, but a worn outer cutter that still has life ``>= move_min`` is moved
    inward onto the worst cutter nearer the centre that would be replaced, instead of being
    thrown away (the outer position gets a new cutter)."""

    kind: ClassVar[str] = "threshold_move"
    move_min: float = Field(0.3, gt=0, le=1, description="Least life worth moving inward.")

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        if not self.enter(life):
            return Plan()
        renew = set(np.flatnonzero(life < self.y).tolist())
        moves: list[Move] = []
        taken: set[int] = set()
        # Outermost sources first, each onto the worst remaining inner target.
        for src in sorted((i for i in renew if life[i] >= self.move_min), reverse=True):
            if src in taken:
                continue
            targets = [
                j
                for j in renew
                if j < src
                and j not in taken
                and life[j] < life[src]
                and j not in {m.source for m in moves}
            ]
            if not targets:
                continue
            dst = min(targets, key=lambda j: (life[j], j))
            moves.append(Move(src, dst))
            taken.update((src, dst))
        replace = tuple(sorted(renew - taken))
        return Plan(replace, tuple(moves))


class WearForecastRule(_Rule):
    """Enter when a cutter is at or below ``x``; then replace every cutter that the last
    stroke's wear rate says fails within ``horizon`` strokes (or is below ``y``)."""

    kind: ClassVar[str] = "wear_forecast"
    x: float = Field(0.0, ge=0, le=1, description="Enter when a cutter's life is at or below x.")
    horizon: float = Field(
        60.0, gt=0, description="Replace cutters failing within this many strokes."
    )
    y: float = Field(0.0, ge=0, le=1, description="Also replace every cutter below y.")

    uses_history: ClassVar[bool] = True
    # The state after the last plan, to read the last stroke's wear from.
    _after: np.ndarray | None = PrivateAttr(default=None)

    def reset(self) -> None:
        self._after = None

    def remember(self, life_after_last_plan: np.ndarray) -> None:
        self._after = np.asarray(life_after_last_plan, dtype=np.float64).copy()

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        after = self._after
        plan = Plan()
        if life.min() <= self.x:
            if after is not None:
                # Blocky breaks show as huge wear; the median of the outer-to-inner ratio is
                # robust, and wear is proportional to radius.
                wear = np.clip(after - life, 0.0, None)
                radius = np.arange(1, len(life) + 1, dtype=np.float64) - 0.5
                rate = (
                    float(np.median(wear[life > 0] / radius[life > 0])) if np.any(life > 0) else 0.0
                )
                per_stroke = rate * radius
            else:
                per_stroke = np.zeros_like(life)
            fails_soon = life <= per_stroke * self.horizon
            plan = Plan(tuple(np.flatnonzero(fails_soon | (life < self.y) | (life <= 0)).tolist()))
        self._after = apply_plan(life, plan).state
        return plan


def mean_wear_per_stroke(config: SiteConfig, episodes: int = 50) -> np.ndarray:
    """Mean life each cutter loses per stroke over geologies of training seeds 0..episodes-1
    (no held-out seed is looked at)."""
    rotations = [
        config.stroke_length
        / (generate_geology(config, np.random.default_rng(s)).penetration / 1e3)
        for s in range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + episodes)
    ]
    return float(np.concatenate(rotations).mean()) * config.rolling_distances / config.cutter_life


class UrgencyRule(_Rule):
    """Enter when a cutter is at zero; renew the broken cutters, and also every cutter that mean
    wear would wear out within ``horizon`` strokes, but only when the soonest of those would fail
    within ``urgency + span_bonus * (1 - extra_span / n)`` strokes, ``extra_span`` being how much
    taking them along widens the entry (the distance penalty makes a far bundle cost up to
    gamma). Found in ``research/`` (docs/agent.md): blocky rock forces most entries, and this
    bundles wear replacements into them only when that pays.

    ``wear`` is the site's mean wear per stroke per cutter (:func:`mean_wear_per_stroke`); left
    out, it is computed for the default site.
    """

    kind: ClassVar[str] = "urgency"
    horizon: float = Field(
        51.0, gt=0, description="Renew cutters failing within this many strokes."
    )
    urgency: float = Field(6.4, gt=0, description="Bundle worn cutters failing within this.")
    span_bonus: float = Field(
        26.0, ge=0, description="Extra strokes of urgency when the bundle adds no span."
    )
    wear: tuple[float, ...] | None = Field(
        None, description="Mean wear per stroke of each cutter (None: the default site's)."
    )
    site_facts: ClassVar[frozenset[str]] = frozenset({"wear"})

    def model_post_init(self, context: Any) -> None:
        if self.wear is None:
            object.__setattr__(self, "wear", _default_site_wear())

    @property
    def name(self) -> str:
        return (
            f"{self.kind}(horizon={self.horizon:g}, urgency={self.urgency:g}, "
            f"span_bonus={self.span_bonus:g})"
        )

    @classmethod
    def for_site(cls, config: SiteConfig, **params: Any) -> UrgencyRule:
        return cls(wear=tuple(mean_wear_per_stroke(config).tolist()), **params)

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        if life.min() > 0:
            return Plan()
        wear = _wear_array(self.wear)
        if wear.shape != life.shape:
            raise ValueError(
                f"observation: {life.shape[0]} cutters, the rule's wear is for {wear.shape[0]}"
            )
        # The rollouts' compiled rule (tbmsim.rollout): the comparisons of the docstring in one
        # pass, a fraction of numpy's per-call cost on one state.
        renew = np.empty(life.shape[0], dtype=np.bool_)
        urgency_mask(
            np.ascontiguousarray(life), wear, float(self.horizon), float(self.urgency),
            float(self.span_bonus), renew,
        )
        return Plan.from_sorted(tuple(np.flatnonzero(renew).tolist()))


@lru_cache(maxsize=1)
def _default_site_wear() -> tuple[float, ...]:
    return tuple(mean_wear_per_stroke(SiteConfig()).tolist())


@lru_cache(maxsize=64)
def _wear_array(wear: tuple[float, ...]) -> np.ndarray:
    """A rule's mean wear as an array, made once per site (a rule is called per request)."""
    array = np.asarray(wear, dtype=np.float64)
    array.flags.writeable = False
    return array


RULE_KINDS: dict[str, type[_Rule]] = {
    cls.kind: cls
    for cls in (
        NeverAct,
        ReplaceBroken,
        ThresholdRule,
        ThresholdMoveRule,
        WearForecastRule,
        UrgencyRule,
    )
}

RuleKind = Literal[
    "never_act", "replace_broken", "threshold", "threshold_move", "wear_forecast", "urgency"
]


def make_rule(kind: str, config: SiteConfig | None = None, **params: Any) -> _Rule:
    """A rule by kind; ``config`` is the site for rules that read site facts (mean wear)."""
    try:
        cls = RULE_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown rule {kind!r}; known: {', '.join(RULE_KINDS)}") from None
    if config is not None and config != SiteConfig() and hasattr(cls, "for_site"):
        return cls.for_site(config, **params)
    return cls(**params)


def load_rule_settings(path: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """The tuned parameters per rule kind, as kept in the repo (``{}`` when never tuned)."""
    path = Path(path) if path is not None else RULE_SETTINGS_PATH
    if not path.exists():
        return {}
    raw = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    return {kind: dict(entry.get("params", {})) for kind, entry in raw.get("rules", {}).items()}


def rule_policies(path: str | Path | None = None, config: SiteConfig | None = None) -> list[_Rule]:
    """Every rule kind, with its tuned settings where there are any."""
    settings = load_rule_settings(path)
    return [make_rule(kind, config, **settings.get(kind, {})) for kind in RULE_KINDS]


def best_rule(path: str | Path | None = None, config: SiteConfig | None = None) -> _Rule:
    """The rule that scored best on the training seeds when tuned (the threshold rule with
    x=0, y=0.5 when the settings file names none). The repo's settings are tuned for the
    default site (``python -m tbmsim tune-rules --site FILE --out FILE`` tunes them for
    another); ``config`` adapts the site facts a rule reads (mean wear), not its parameters."""
    path = Path(path) if path is not None else RULE_SETTINGS_PATH
    raw = yaml.safe_load(path.read_text(encoding="utf-8")) if path.exists() else None
    if raw and raw.get("best") in RULE_KINDS:
        kind = raw["best"]
        return make_rule(kind, config, **raw["rules"][kind].get("params", {}))
    return ThresholdRule(x=0.0, k=0, y=0.5)


def load_best_rule(path: str | Path, config: SiteConfig | None = None) -> _Rule:
    """:func:`best_rule` from a settings file someone named (a site's own tuning): a missing,
    unreadable or malformed file is a :class:`ValueError` naming the file and what is wrong,
    never a silent fallback to another rule."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise ValueError(f"{path}: cannot read rule settings ({err})") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("rules"), dict):
        raise ValueError(f"{path}: not a rule settings file (no 'rules' mapping)")
    kind = raw.get("best")
    if kind not in RULE_KINDS:
        raise ValueError(f"{path}: best: {kind!r} is not one of {', '.join(RULE_KINDS)}")
    entry = raw["rules"].get(kind)
    params = entry.get("params", {}) if isinstance(entry, dict) else None
    if not isinstance(params, dict):
        raise ValueError(f"{path}: rules.{kind}.params: missing or not a mapping")
    try:
        return make_rule(kind, config, **params)
    except ValidationError as err:
        problems = "; ".join(
            f"rules.{kind}.params.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
            for e in err.errors()
        )
        raise ValueError(f"{path}: {problems}") from None
