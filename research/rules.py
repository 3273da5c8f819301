"""Rules that bundle wear replacements into the entries that blocky rock forces anyway.

Why: with the bearing check on, a cutter broken by blocky rock must be replaced in the very next
stroke (otherwise the stroke scores 0), so about 44 entries per episode are forced. Each entry
costs delta = 0.15 plus gamma*(span+1)/n; a replaced cutter costs only alpha*w_i/C_w (about
0.003). A worn-out cutter costs nothing if it is replaced in the stroke after it wore out, so the
rules wait for a cutter to reach zero and then decide which cutters to renew with it.

Every rule here decides from the observed lives alone, so an actor with the plain observation
can imitate it.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import Field

from tbmsim.actions import Plan
from tbmsim.config import SiteConfig
from tbmsim.geology import generate_geology
from tbmsim.policies import _Rule

__all__ = ["mean_wear_per_stroke", "HorizonRule", "UrgencyRule"]

_WEAR_SAMPLE_EPISODES = 50


def mean_wear_per_stroke(config: SiteConfig, episodes: int = _WEAR_SAMPLE_EPISODES) -> np.ndarray:
    """Mean life each cutter loses per stroke, over geologies drawn from fixed training seeds.

    Seeds 0..episodes-1 are training seeds (tbmsim.evaluation.TRAIN_SEED_BASE), so no held-out
    information leaks into the rule.
    """
    rotations = []
    for seed in range(episodes):
        geology = generate_geology(config, np.random.default_rng(seed))
        rotations.append(config.stroke_length / (geology.penetration / 1000.0))
    mean_rotations = float(np.concatenate(rotations).mean())
    return mean_rotations * config.rolling_distances / config.cutter_life


class HorizonRule(_Rule):
    """Enter when a cutter is at zero; renew it and every cutter that mean wear would wear out
    within ``horizon`` strokes."""

    kind: ClassVar[str] = "horizon"
    horizon: float = Field(
        40.0, gt=0, description="Renew cutters failing within this many strokes."
    )
    wear: tuple[float, ...] = Field(description="Mean wear per stroke of each cutter.")

    @property
    def name(self) -> str:
        return f"{self.kind}(horizon={self.horizon:g})"

    @classmethod
    def for_site(cls, config: SiteConfig, **params: float) -> HorizonRule:
        return cls(wear=tuple(mean_wear_per_stroke(config).tolist()), **params)

    def renew_below(self) -> np.ndarray:
        return np.minimum(np.asarray(self.wear) * self.horizon, 1.0)

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        if life.min() > 0:
            return Plan()
        renew = (life <= 0) | (life < self.renew_below())
        return Plan(tuple(np.flatnonzero(renew).tolist()))


class UrgencyRule(HorizonRule):
    """Like :class:`HorizonRule`, but an entry that only has to renew broken inner cutters takes
    the worn outer ones along only when one of them would fail within ``urgency`` strokes; the
    span penalty makes a far-away bundle cost up to gamma = 0.1."""

    kind: ClassVar[str] = "urgency"
    urgency: float = Field(20.0, gt=0, description="Bundle worn cutters failing within this.")
    span_bonus: float = Field(
        0.0, ge=0, description="Extra strokes of urgency when the bundle adds no span."
    )

    @property
    def name(self) -> str:
        return (
            f"{self.kind}(horizon={self.horizon:g}, urgency={self.urgency:g}, "
            f"span_bonus={self.span_bonus:g})"
        )

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        if life.min() > 0:
            return Plan()
        wear = np.asarray(self.wear)
        broken = life <= 0
        worn = ~broken & (life < self.renew_below())
        if worn.any():
            soonest = float((life[worn] / wear[worn]).min())
            both = np.flatnonzero(broken | worn)
            alone = np.flatnonzero(broken)
            # The bundle is worth more the less span it adds to what the entry covers anyway.
            extra_span = (both.max() - both.min()) - (alone.max() - alone.min())
            if soonest >= self.urgency + self.span_bonus * (1 - extra_span / len(life)):
                worn[:] = False
        return Plan(tuple(np.flatnonzero(broken | worn).tolist()))


class BundleRule(HorizonRule):
    """:class:`UrgencyRule` plus free riders: a worn cutter inside the span the entry covers
    anyway costs only its replacement (alpha*w_i/C_w), so it is renewed with a longer horizon
    ``free_horizon``; worn cutters outside that span are taken along, all of them, only when one
    would fail within ``urgency`` strokes."""

    kind: ClassVar[str] = "bundle"
    urgency: float = Field(20.0, gt=0, description="Bundle worn cutters failing within this.")
    free_horizon: float = Field(
        80.0, gt=0, description="Renew cutters inside the span failing within this."
    )

    @property
    def name(self) -> str:
        return (
            f"{self.kind}(horizon={self.horizon:g}, urgency={self.urgency:g}, "
            f"free_horizon={self.free_horizon:g})"
        )

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        if life.min() > 0:
            return Plan()
        wear = np.asarray(self.wear)
        remaining = life / wear
        renew = life <= 0
        worn = ~renew & (remaining < self.horizon)
        if worn.any() and float(remaining[worn].min()) < self.urgency:
            renew |= worn
        acted = np.flatnonzero(renew)
        inside = np.zeros_like(renew)
        inside[acted.min() : acted.max() + 1] = True
        renew |= inside & (remaining < self.free_horizon)
        return Plan(tuple(np.flatnonzero(renew).tolist()))
