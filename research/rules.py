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
from tbmsim.policies import UrgencyRule, _Rule, mean_wear_per_stroke

# The urgency rule started here and now lives in tbmsim.policies (the repo's best rule); it is
# re-exported so the experiments keep one import.
__all__ = ["mean_wear_per_stroke", "BundleRule", "HorizonRule", "UrgencyRule"]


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
