"""Site configuration: every number of the simulation (docs/model.md, Table 2 of the paper).

A :class:`SiteConfig` is immutable and validated by pydantic; a bad value is refused with a
message naming the field. It round-trips through YAML so a site can keep its own file.
"""

from __future__ import annotations

import hashlib
import json
import math
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

__all__ = [
    "JV_ZERO_THRUST", "SiteConfig", "ConfigError", "load_config", "save_config", "site_digest"
]

# Eq. 2, TF = D * (-523 ln Jv + 2312), is 0 at this joint count and negative above it.
JV_ZERO_THRUST = math.exp(2312 / 523)


class ConfigError(ValueError):
    """A site configuration that cannot be used; the message names the field."""


class SiteConfig(BaseModel):
    """One site's cutterhead, geology and reward settings (defaults: docs/model.md, section 3)."""

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)

    cutterhead_diameter: float = Field(8.0, gt=0, description="Cutterhead diameter D [m].")
    track_spacing: float = Field(0.1, gt=0, description="Spacing of the cutter tracks [m].")
    cutter_life: float = Field(
        400_000.0,
        gt=0,
        description="Rolling distance a cutter lasts [m]; the published code's 400,000 m "
        "(the paper's text says 40,000 m).",
    )
    stroke_length: float = Field(1.8, gt=0, description="Advance of one stroke l_s [m].")
    strokes_per_episode: int = Field(1000, ge=1, description="Strokes n_s in one episode.")
    jv_low: float = Field(0.0, ge=0, description="Lower bound of the joint count Jv [joints/m3].")
    jv_high: float = Field(22.0, gt=0, description="Upper bound of the joint count Jv [joints/m3].")
    ucs_center: float = Field(80.0, gt=0, description="Lowest intact rock UCS [MPa].")
    ucs_range: float = Field(30.0, ge=0, description="Span of UCS above ucs_center [MPa].")
    good_cutter_threshold: float = Field(
        0.85, gt=0, le=1, description="t: below n*t good cutters the reward is -1."
    )
    alpha: float = Field(0.1, ge=0, le=1, description="Weight of the replacement penalty.")
    beta: float = Field(0.65, ge=0, le=1, description="Weight of the movement penalty.")
    gamma: float = Field(0.1, ge=0, le=1, description="Weight of the distance penalty.")
    delta: float = Field(0.15, ge=0, le=1, description="Weight of entering the cutterhead.")
    check_bearing_failure: bool = Field(True, description="Apply eq. 4's bearing-failure branch.")
    bearing_failure_penalty: float = Field(
        0.0, ge=-1, le=1, description="Reward of a stroke with a bearing failure."
    )
    bearing_check_mode: Literal["paper", "code"] = Field(
        "paper",
        description="'paper': a cutter that blocky rock broke in the previous stroke is still at "
        "0 after this stroke's action; 'code': the published code's check on the cutters this "
        "stroke's event is about to break.",
    )
    blocky_max_cutters: int = Field(
        3, ge=1, description="Most cutters one blocky event breaks (the code: 3; the paper: 4)."
    )
    blocky_rate_scale: float = Field(
        1.0,
        ge=0,
        le=100,
        allow_inf_nan=False,
        description="Factor on Table 1's chance of a blocky event per stroke (capped at 1); a "
        "site's own from `python -m trainer calibrate`. 1: the paper's table.",
    )
    # A site engineer's units: they price what a policy does; the reward stays the paper's.
    entry_minutes: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="Downtime of one cutterhead entry (inspection) [min]; the paper's first "
        "code: 25. Unset: no downtime figures.",
    )
    cutter_change_minutes: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="Downtime of changing one cutter (a replacement, or a move with its new "
        "cutter) [min]; the paper's first code: up to 75. Unset: no downtime figures.",
    )
    cutter_price: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="Price of one new disc cutter, in the site's currency. Unset: no cost figures.",
    )

    @model_validator(mode="after")
    def _check_consistency(self) -> SiteConfig:
        total = self.alpha + self.beta + self.gamma + self.delta
        if abs(total - 1.0) > 1e-9:
            raise ValueError(
                f"alpha + beta + gamma + delta must sum to 1 (within 1e-9), got {total!r}"
            )
        if self.jv_high <= self.jv_low:
            raise ValueError(
                f"jv_high ({self.jv_high}) must be greater than jv_low ({self.jv_low})"
            )
        if self.jv_high >= JV_ZERO_THRUST:
            # eq. 2 turns negative there: negative penetration, wear that adds life.
            raise ValueError(
                f"jv_high ({self.jv_high}) must be below e^(2312/523) = {JV_ZERO_THRUST:.2f} "
                "joints/m3, where eq. 2's thrust falls to 0"
            )
        if self.track_spacing * 1.5 > self.cutterhead_diameter / 2:
            raise ValueError(
                "track_spacing is too large for the cutterhead_diameter: fewer than 2 cutters fit"
            )
        if self.blocky_max_cutters > self.n_cutters:
            raise ValueError(
                f"blocky_max_cutters ({self.blocky_max_cutters}) exceeds the number of cutters "
                f"({self.n_cutters})"
            )
        return self

    # Derived geometry; cached because the environment reads it every stroke.
    @cached_property
    def n_cutters(self) -> int:
        """n = round((D/2 - spacing/2) / spacing) + 1 (Python's round, docs/model.md section 1)."""
        return (
            round((self.cutterhead_diameter / 2 - self.track_spacing / 2) / self.track_spacing) + 1
        )

    @cached_property
    def cutter_radii(self) -> np.ndarray:
        """Radius of each cutter [m], index 0 the centre-most."""
        idx = np.arange(self.n_cutters, dtype=np.float64)
        return (idx + 1) * self.track_spacing - self.track_spacing / 2

    @cached_property
    def rolling_distances(self) -> np.ndarray:
        """Distance each cutter rolls per cutterhead rotation [m]."""
        return 2 * math.pi * self.cutter_radii

    @cached_property
    def cutter_weights(self) -> np.ndarray:
        """w = linspace(1, 2, n): outer cutters cost more to work on."""
        return np.linspace(1.0, 2.0, self.n_cutters)

    @cached_property
    def cutter_weight_list(self) -> list[float]:
        """The weights as Python floats (summed per stroke over a few indices)."""
        return self.cutter_weights.tolist()

    @cached_property
    def cutter_weight_sum(self) -> float:
        """C_w = sum(w)."""
        return float(self.cutter_weights.sum())

    @cached_property
    def min_good_cutters(self) -> int:
        """Fewest good cutters that keep the reward above -1 (n_good >= n*t)."""
        return math.ceil(self.n_cutters * self.good_cutter_threshold - 1e-12)

    def with_overrides(self, **overrides: Any) -> SiteConfig:
        """A validated copy with some fields changed (unknown fields are refused)."""
        return build_config({**self.model_dump(), **overrides})


def _format_validation_error(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        field = ".".join(str(p) for p in e["loc"]) or "config"
        parts.append(f"{field}: {e['msg']}")
    return "invalid site config: " + "; ".join(parts)


def build_config(values: dict[str, Any] | None = None) -> SiteConfig:
    """Validate a mapping into a :class:`SiteConfig`, raising :class:`ConfigError`."""
    try:
        return SiteConfig.model_validate(values or {})
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err)) from None


def load_config(path: str | Path) -> SiteConfig:
    """Read a site configuration from a YAML file (missing fields take their defaults)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"cannot read site config {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"site config {path} is not valid YAML: {err}") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"site config {path} must be a mapping of field: value")
    return build_config(raw)


def save_config(config: SiteConfig, path: str | Path) -> None:
    """Write a site configuration as YAML (all fields, so the file is self-contained)."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(), sort_keys=False), encoding="utf-8")


def site_digest(site: SiteConfig) -> str:
    """SHA-256 of the site's canonical JSON: two manifests name the same site when equal."""
    canonical = json.dumps(site.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()
