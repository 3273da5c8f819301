"""Geology of one episode: bounded random walks, the Delisio et al. (2014) penetration model
(eq. 1-3 of the paper) and Table 1 blocky cutter failures. Or a site's own geology log.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tbmsim.config import JV_ZERO_THRUST, SiteConfig

__all__ = [
    "Geology",
    "GeologyLogError",
    "bounded_random_walk",
    "blocky_chance",
    "blocky_failure_chance",
    "fpi_blocky",
    "thrust_force",
    "penetration_rate",
    "generate_geology",
    "load_geology_log",
    "THRUST_CAP_KN",
]

THRUST_CAP_KN = 20_000.0
WALK_STEP = 0.05
# Only an exact 0 is nudged: log(0) and 0**-0.82 would be infinite (docs/model.md, 4.2).
_SMALLEST_JV = float(np.finfo(np.float64).tiny)


class GeologyLogError(ValueError):
    """A geology log that cannot be replayed; the message names the line and column."""


@dataclass(frozen=True)
class Geology:
    """Per-stroke ground conditions of one episode (arrays of length n_s).

    ``blocky_broken[s]`` holds the cutters that the blocky event at the end of stroke ``s``
    breaks (empty when there is none).
    """

    jv: np.ndarray
    ucs: np.ndarray
    fpi: np.ndarray
    thrust: np.ndarray
    penetration: np.ndarray
    blocky_broken: list[np.ndarray] = field(repr=False)

    def __len__(self) -> int:
        return len(self.penetration)

    @property
    def blocky_events(self) -> int:
        return sum(1 for b in self.blocky_broken if len(b))


def bounded_random_walk(rng: np.random.Generator, n_steps: int) -> np.ndarray:
    """A walk in [0, 1]: start uniform, add uniform(-0.05, 0.05) steps; a step that would leave
    [0, 1] is taken in the opposite direction. Returns the ``n_steps`` values after the start.
    """
    x = float(rng.uniform(0.0, 1.0))
    moves = rng.uniform(-WALK_STEP, WALK_STEP, size=n_steps).tolist()
    out = np.empty(n_steps, dtype=np.float64)
    # Sequential by nature (each step depends on the last); 1000 float ops per episode.
    for s, move in enumerate(moves):
        nxt = x + move
        x = nxt if 0.0 <= nxt <= 1.0 else x - move
        out[s] = x
    return out


def fpi_blocky(jv: np.ndarray, ucs: np.ndarray) -> np.ndarray:
    """eq. 1: FPI_blocky = e^6 * Jv^-0.82 * UCS^0.17 [kN/m/mm/rot]."""
    jv = np.where(jv == 0.0, _SMALLEST_JV, jv)
    return np.exp(6.0) * jv**-0.82 * ucs**0.17


def thrust_force(jv: np.ndarray, diameter: float) -> np.ndarray:
    """eq. 2: TF = D * (-523 ln Jv + 2312) [kN], capped at 20,000 kN."""
    jv = np.where(jv == 0.0, _SMALLEST_JV, jv)
    return np.minimum(diameter * (-523.0 * np.log(jv) + 2312.0), THRUST_CAP_KN)


def penetration_rate(thrust: np.ndarray, fpi: np.ndarray, diameter: float) -> np.ndarray:
    """eq. 3: p = TF / (D * FPI_blocky) [mm/rot]."""
    return thrust / (diameter * fpi)


def blocky_failure_chance(fpi: np.ndarray) -> np.ndarray:
    """Table 1: chance per stroke that a blocky event breaks cutters, from FPI_blocky."""
    fpi = np.asarray(fpi, dtype=np.float64)
    chance = np.zeros_like(fpi)
    chance[(fpi > 200) & (fpi <= 300)] = 1 / 100
    chance[(fpi > 100) & (fpi <= 200)] = 1 / 50
    chance[(fpi >= 50) & (fpi <= 100)] = 1 / 10
    chance[fpi < 50] = 1 / 100
    return chance


def blocky_chance(fpi: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Table 1's chance times a site's ``blocky_rate_scale``, at most 1 (scale 1: the table
    itself, bit for bit)."""
    chance = blocky_failure_chance(fpi)
    return chance if scale == 1.0 else np.minimum(chance * scale, 1.0)


def draw_blocky_failures(
    rng: np.random.Generator,
    fpi: np.ndarray,
    n_cutters: int,
    max_cutters: int,
    scale: float = 1.0,
) -> list[np.ndarray]:
    """Per stroke, with Table 1's chance (times ``scale``), 1..max_cutters distinct random
    cutters break."""
    hits = rng.random(len(fpi)) < blocky_chance(fpi, scale)
    none = np.empty(0, dtype=np.intp)
    broken = [none] * len(fpi)
    for stroke in np.flatnonzero(hits).tolist():
        size = int(rng.integers(1, max_cutters + 1))
        broken[stroke] = np.sort(rng.choice(n_cutters, size=size, replace=False)).astype(np.intp)
    return broken


def generate_geology(config: SiteConfig, rng: np.random.Generator) -> Geology:
    """Draw one episode's geology from ``rng`` (Jv walk, UCS walk, then blocky events)."""
    n_s = config.strokes_per_episode
    jv = bounded_random_walk(rng, n_s) * (config.jv_high - config.jv_low) + config.jv_low
    ucs = config.ucs_center + bounded_random_walk(rng, n_s) * config.ucs_range
    return _geology_from_ground(config, rng, jv, ucs)


def _geology_from_ground(
    config: SiteConfig, rng: np.random.Generator, jv: np.ndarray, ucs: np.ndarray
) -> Geology:
    fpi = fpi_blocky(jv, ucs)
    thrust = thrust_force(jv, config.cutterhead_diameter)
    penetration = penetration_rate(thrust, fpi, config.cutterhead_diameter)
    broken = draw_blocky_failures(
        rng, fpi, config.n_cutters, config.blocky_max_cutters, config.blocky_rate_scale
    )
    return Geology(jv, ucs, fpi, thrust, penetration, broken)


def _parse_positive(value: str, line: int, column: str, *, allow_zero: bool) -> float:
    try:
        number = float(value)
    except ValueError:
        raise GeologyLogError(
            f"line {line}, column '{column}': {value!r} is not a number"
        ) from None
    if not np.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        rule = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise GeologyLogError(f"line {line}, column '{column}': {value!r} must be {rule}")
    return number


def load_geology_log(path: str | Path, config: SiteConfig, rng: np.random.Generator) -> Geology:
    """Read a site's per-stroke geology from CSV so the simulation replays real ground.

    Columns: either ``jv`` and ``ucs`` (FPI, thrust, penetration and blocky events follow from
    eq. 1-3 and Table 1), or ``penetration`` in mm/rot with optional ``fpi`` (for Table 1's blocky
    chances; without it no blocky events are drawn). Optional ``blocky_broken``: cutter indices
    broken at the end of that stroke, separated by ';' (replaces the drawn events). The log must
    hold at least ``strokes_per_episode`` rows; only the first n_s are used.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise GeologyLogError(f"cannot read geology log {path}: {err.strerror}") from None
    reader = csv.DictReader(text.splitlines())
    columns = [c.strip() for c in (reader.fieldnames or [])]
    if not columns:
        raise GeologyLogError("line 1: the geology log has no header row")
    reader.fieldnames = columns
    has_ground = "jv" in columns and "ucs" in columns
    if not has_ground and "penetration" not in columns:
        raise GeologyLogError(
            "line 1: the header must name columns 'jv' and 'ucs', or 'penetration'"
        )
    n_s = config.strokes_per_episode
    jv, ucs, pen, fpi, broken_given = [], [], [], [], []
    for row in reader:
        line = reader.line_num
        if len(jv) + len(pen) >= n_s:
            break
        if None in row or any(v is None for v in row.values()):
            raise GeologyLogError(f"line {line}: expected {len(columns)} columns")
        if has_ground:
            joints = _parse_positive(row["jv"], line, "jv", allow_zero=True)
            if joints >= JV_ZERO_THRUST:
                raise GeologyLogError(
                    f"line {line}, column 'jv': {row['jv']!r} must be below "
                    f"{JV_ZERO_THRUST:.2f}, where eq. 2's thrust falls to 0"
                )
            jv.append(joints)
            ucs.append(_parse_positive(row["ucs"], line, "ucs", allow_zero=False))
        else:
            pen.append(_parse_positive(row["penetration"], line, "penetration", allow_zero=False))
            if "fpi" in columns:
                fpi.append(_parse_positive(row["fpi"], line, "fpi", allow_zero=False))
        if "blocky_broken" in columns:
            cell = row["blocky_broken"].strip()
            indices = []
            for part in filter(None, (p.strip() for p in cell.split(";"))):
                if not part.isdigit() or int(part) >= config.n_cutters:
                    raise GeologyLogError(
                        f"line {line}, column 'blocky_broken': {part!r} is not a cutter index "
                        f"in 0..{config.n_cutters - 1}"
                    )
                indices.append(int(part))
            broken_given.append(np.unique(np.array(indices, dtype=np.intp)))
    rows = len(jv) if has_ground else len(pen)
    if rows < n_s:
        raise GeologyLogError(
            f"line {rows + 2}: the log holds {rows} strokes, strokes_per_episode is {n_s}"
        )
    if has_ground:
        geology = _geology_from_ground(config, rng, np.array(jv), np.array(ucs))
    else:
        p = np.array(pen)
        f = np.array(fpi) if fpi else np.full(n_s, np.nan)
        nan = np.full(n_s, np.nan)
        broken = (
            draw_blocky_failures(
                rng, f, config.n_cutters, config.blocky_max_cutters, config.blocky_rate_scale
            )
            if fpi
            else [np.empty(0, dtype=np.intp)] * n_s
        )
        geology = Geology(nan, nan.copy(), f, nan.copy(), p, broken)
    if broken_given:
        geology = Geology(
            geology.jv, geology.ucs, geology.fpi, geology.thrust, geology.penetration, broken_given
        )
    return geology
