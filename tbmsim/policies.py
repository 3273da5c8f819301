"""Rule-based policies that model today's operator practice.

Each policy is a callable ``observation -> Plan`` with a ``reset()`` called at the start of every
episode (some rules remember the last stroke). The tuned settings of the parametrised rules live
in ``tbmsim/rule_settings.yaml`` (written by ``python -m tbmsim tune-rules``).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr

from tbmsim.actions import Move, Plan, apply_plan

__all__ = [
    "Policy",
    "NeverAct",
    "ReplaceBroken",
    "ThresholdRule",
    "ThresholdMoveRule",
    "WearForecastRule",
    "RULE_SETTINGS_PATH",
    "load_rule_settings",
    "rule_policies",
    "best_rule",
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


RULE_KINDS: dict[str, type[_Rule]] = {
    cls.kind: cls
    for cls in (NeverAct, ReplaceBroken, ThresholdRule, ThresholdMoveRule, WearForecastRule)
}

RuleKind = Literal["never_act", "replace_broken", "threshold", "threshold_move", "wear_forecast"]


def make_rule(kind: str, **params: Any) -> _Rule:
    try:
        cls = RULE_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown rule {kind!r}; known: {', '.join(RULE_KINDS)}") from None
    return cls(**params)


def load_rule_settings(path: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """The tuned parameters per rule kind, as kept in the repo (``{}`` when never tuned)."""
    path = Path(path) if path is not None else RULE_SETTINGS_PATH
    if not path.exists():
        return {}
    raw = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    return {kind: dict(entry.get("params", {})) for kind, entry in raw.get("rules", {}).items()}


def rule_policies(path: str | Path | None = None) -> list[_Rule]:
    """Every rule kind, with its tuned settings where there are any."""
    settings = load_rule_settings(path)
    return [make_rule(kind, **settings.get(kind, {})) for kind in RULE_KINDS]


def best_rule(path: str | Path | None = None) -> _Rule:
    """The rule that scored best on the training seeds when tuned (the threshold rule with
    x=0, y=0.5 when the settings file names none)."""
    path = Path(path) if path is not None else RULE_SETTINGS_PATH
    raw = yaml.safe_load(path.read_text(encoding="utf-8")) if path.exists() else None
    if raw and raw.get("best") in RULE_KINDS:
        kind = raw["best"]
        return make_rule(kind, **raw["rules"][kind].get("params", {}))
    return ThresholdRule(x=0.0, k=0, y=0.5)
