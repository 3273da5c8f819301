"""``trainer calibrate``: a TBM's own stream of strokes calibrates its site.

The service keeps each machine's strokes as a ledger keyed by (``tbm_id``, ``stroke``)
(docs/service.md, "The stroke ledger"). Between two consecutive strokes ``s`` and ``s + 1`` the
cutters went from the state after the plan carried out at ``s`` (the reported lives with the
performed plan applied: ``tbmsim.actions.apply_plan``) to the lives reported at ``s + 1``. By
the simulation's stroke (docs/model.md, section 5) each cutter ``i`` loses

    wear_i = rotations * rolling_distance_i / cutter_life,    rotations = l_s / (p / 1000)

unless it hits 0 (the floor) or blocky rock breaks it. So:

- **with the stroke's penetration** ``p`` (``penetration`` of the request at ``s + 1``: the
  stroke just bored), every cutter still above 0 at ``s + 1`` measures ``1 / cutter_life``
  directly; the estimate pools them by least squares over all pairs (a ratio estimator), and
  its 95% interval comes from the pairs' scatter around it;
- **without it**, each pair measures only ``rotations / cutter_life`` (the wear per stroke);
  the life then follows from the rotations per stroke that the base site's geology model
  gives on average, and its interval spans how much the mean rotations of a stream this long
  vary between ground drawn from that model (docs/trainer.md, "Calibrating a site").

A cutter that is at 0 at ``s + 1`` although its life after the plan was well above the wear
that stroke caused was broken by blocky rock (also where the request's ``blocky_broken`` says
so). The share of pairs with a break, against Table 1's mean chance on the base site's ground,
is the site's ``blocky_rate_scale``.

The stream is read straight from the service's database by a small SQL reader (not the
service's ORM), like ``trainer retrain``'s. What was done at a stroke is the decision in force
on its recommendation (the newest feedback, a correction superseding what it corrects):
``modified`` its ``performed`` plan, ``rejected`` nothing, ``accepted`` or no feedback the
recommended (model's) plan, as the service itself assumes for a machine's previous state.
A stream that is too short, has gaps, or contradicts itself (a cutter gaining life without a
replacement or a move; a cutter reported broken that still has life; no wear at all) is refused
with one line naming the stroke.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.stats import chi2
from sqlalchemy import select

from tbmsim.actions import Plan, PlanError, apply_plan, plan_from_json
from tbmsim.config import SiteConfig
from tbmsim.geology import (
    blocky_failure_chance,
    fpi_blocky,
    generate_geology,
    penetration_rate,
    thrust_force,
)
from trainer.retrain import FEEDBACK, RECOMMENDATIONS, read_service_database
from trainer.training import TrainerError

__all__ = [
    "Calibration",
    "Estimate",
    "MIN_STROKES",
    "StreamStroke",
    "calibrate_stream",
    "read_stream",
    "run_calibrate",
    "write_site",
]

# Fewer pairs than this say too little about a life of several hundred thousand metres.
MIN_STROKES = 100
# Lives are compared with this slack: a site that rounds the lives it reports still passes
# (rounding keeps their order), a cutter that gains life does not.
LIFE_TOLERANCE = 1e-6
# A cutter at 0 whose life after the plan exceeded the stroke's wear by this factor did not
# wear out: blocky rock broke it.
BREAK_MARGIN = 1.25
# Ground drawn from the base site's model for the mean rotations per stroke (no penetration)
# and Table 1's mean chance: episodes of the stream's length, from a fixed seed.
GROUND_EPISODES = 200
GROUND_SEED = 15_000_000
Z95 = 1.959963984540054


class CalibrationError(TrainerError):
    """A stream that cannot calibrate a site; the message is one line naming why."""


@dataclass(frozen=True)
class StreamStroke:
    """One stored stroke of a machine and what was done at it."""

    stroke: int
    recommendation_id: str
    life: np.ndarray
    """The lives reported before the plan (after the stroke before)."""
    blocky_broken: tuple[int, ...]
    """Cutters the request says blocky rock broke in the stroke before."""
    penetration: float | None
    """Penetration of the stroke before [mm/rot], as reported."""
    thrust: float | None
    """Thrust of the stroke before [kN], as reported."""
    performed: Plan
    decision: str | None


@dataclass(frozen=True)
class Estimate:
    value: float
    low: float
    high: float
    """The 95% interval."""


@dataclass
class Calibration:
    tbm_id: str
    first_stroke: int
    last_stroke: int
    pairs: int
    pairs_with_penetration: int
    method: str
    """'penetration' or 'wear only' (no penetration: the life rests on the base site's ground)."""
    cutter_life: Estimate
    wear_per_stroke: Estimate
    """Mean wear per stroke of the outermost cutter, in lives."""
    blocky_events: int
    """Strokes with a blocky break (reported or inferred)."""
    blocky_events_per_stroke: Estimate
    cutters_per_event: float
    table_events_per_stroke: float
    """Table 1's mean chance per stroke: on the stream's own ground (from its penetration and
    thrust), else on the base site's."""
    blocky_rate_scale: Estimate
    site: SiteConfig
    notes: list[str] = field(default_factory=list)


def _recommended_plan(row: Any) -> Plan:
    # The model's plan (``replace``/``move``): what 'accepted' means to the service's previous
    # state, to ``retrain`` and to the operator page ("Accept model's plan"). An operator who
    # carries out the rule's plan instead sends it as 'modified' with ``performed``.
    return plan_from_json({"replace": row.replace or [], "move": row.move or []}, "recommendation")


def read_stream(url: str, tbm_id: str) -> list[StreamStroke]:
    """The machine's stored strokes, in stroke order, each with what was done at it."""
    r, f = RECOMMENDATIONS.c, FEEDBACK.c
    strokes = (
        select(r.id, r.stroke, r.cutter_life, r.blocky_broken, r.replace, r.move, r.penetration,
               r.thrust)
        .where(r.tbm_id == tbm_id, r.stroke.is_not(None))
        .order_by(r.stroke)
    )
    decisions = (
        select(f.recommendation_id, f.decision, f.performed)
        .join_from(FEEDBACK, RECOMMENDATIONS, f.recommendation_id == r.id)
        .where(r.tbm_id == tbm_id)
        .order_by(f.id)
    )
    def read(conn):
        # Oldest first: the last one per recommendation is the decision in force.
        rows = conn.execute(strokes).all()
        return rows, {d.recommendation_id: d for d in conn.execute(decisions)}

    rows, current = read_service_database(url, read, "the strokes", CalibrationError)
    out = []
    for row in rows:
        decision = current.get(row.id)
        try:
            if decision is None or decision.decision == "accepted":
                plan = _recommended_plan(row)
            elif decision.decision == "rejected":
                plan = Plan()
            else:
                plan = plan_from_json(decision.performed or {}, "performed")
        except PlanError as err:
            raise CalibrationError(
                f"stroke {row.stroke} of {tbm_id!r}: its plan cannot be read ({err.field}: "
                f"{err.rule})"
            ) from None
        out.append(
            StreamStroke(
                stroke=int(row.stroke),
                recommendation_id=row.id,
                life=np.asarray(row.cutter_life, dtype=np.float64),
                blocky_broken=tuple(int(i) for i in (row.blocky_broken or [])),
                penetration=None if row.penetration is None else float(row.penetration),
                thrust=None if row.thrust is None else float(row.thrust),
                performed=plan,
                decision=None if decision is None else decision.decision,
            )
        )
    return out


def _check_stream(
    strokes: list[StreamStroke], tbm_id: str, site: SiteConfig, min_strokes: int
) -> None:
    if not strokes:
        raise CalibrationError(f"no strokes of {tbm_id!r} are stored (requests with that tbm_id "
                               "and a stroke number)")
    if len(strokes) < min_strokes + 1:
        raise CalibrationError(
            f"{tbm_id!r} has {len(strokes)} strokes stored; calibrate needs at least "
            f"{min_strokes + 1} consecutive ones"
        )
    n = site.n_cutters
    for before, after in zip(strokes, strokes[1:], strict=False):
        if after.stroke != before.stroke + 1:
            missing = (
                f"stroke {before.stroke + 1} is"
                if after.stroke == before.stroke + 2
                else f"strokes {before.stroke + 1} to {after.stroke - 1} are"
            )
            raise CalibrationError(
                f"the stream of {tbm_id!r} has a gap: {missing} missing; calibrate reads "
                "consecutive strokes (a new drive is a new tbm_id)"
            )
    for s in strokes:
        if s.life.shape != (n,):
            raise CalibrationError(
                f"stroke {s.stroke} of {tbm_id!r} reports {s.life.size} cutters, the site has "
                f"{n} (--site)"
            )
        try:
            s.performed.validate(n)
        except PlanError as err:
            raise CalibrationError(
                f"stroke {s.stroke} of {tbm_id!r}: the plan carried out is invalid ({err.field}: "
                f"{err.rule})"
            ) from None
        for i in s.blocky_broken:
            if not 0 <= i < n or s.life[i] > LIFE_TOLERANCE:
                raise CalibrationError(
                    f"the stream of {tbm_id!r} contradicts itself: stroke {s.stroke} reports "
                    f"cutter {i} broken by blocky rock, but its life is "
                    f"{s.life[i] if 0 <= i < n else 'not reported'}"
                )


@dataclass(frozen=True)
class _Pair:
    stroke: int
    after_plan: np.ndarray
    reported: np.ndarray
    reported_broken: tuple[int, ...]
    penetration: float | None
    thrust: float | None


def _pairs(strokes: list[StreamStroke], tbm_id: str) -> list[_Pair]:
    pairs = []
    for before, after in zip(strokes, strokes[1:], strict=False):
        after_plan = apply_plan(before.life, before.performed).state
        gained = after.life - after_plan
        worst = int(np.argmax(gained))
        if gained[worst] > LIFE_TOLERANCE:
            raise CalibrationError(
                f"the stream of {tbm_id!r} contradicts itself: from stroke {before.stroke} to "
                f"{after.stroke} cutter {worst} went from {after_plan[worst]:.4f} (after the plan "
                f"carried out, decision {before.decision or 'none: the recommended plan'}) to "
                f"{after.life[worst]:.4f} without a replacement or a move; the stored plan or "
                "decision is not what was done"
            )
        pairs.append(_Pair(before.stroke, after_plan, after.life, after.blocky_broken,
                           after.penetration, after.thrust))
    return pairs


def _ratio_estimate(numerators: np.ndarray, denominators: np.ndarray) -> tuple[float, float]:
    """Ratio estimator sum(N) / sum(D) over pairs and its standard error from their scatter."""
    theta = float(numerators.sum() / denominators.sum())
    k = len(numerators)
    residual = numerators - theta * denominators
    se = math.sqrt(float((residual**2).sum()) / max(k - 1, 1) / k) / float(denominators.mean())
    return theta, se


def _poisson(events: int, exposure: float) -> Estimate:
    """events / exposure with Garwood's exact 95% interval for a Poisson count."""
    low = 0.0 if events == 0 else float(chi2.ppf(0.025, 2 * events)) / 2
    high = float(chi2.ppf(0.975, 2 * events + 2)) / 2
    return Estimate(events / exposure, low / exposure, high / exposure)


def _stroke_fpi(penetration: np.ndarray, thrust: np.ndarray, site: SiteConfig) -> np.ndarray:
    """FPI_blocky of each stroke from what the TBM logged: eq. 3 solved for it where the thrust
    is reported; else eq. 1-3 solved for Jv at the middle of the site's UCS (the penetration
    rises with Jv on the whole range, and UCS moves FPI by UCS^0.17, a few per cent)."""
    diameter = site.cutterhead_diameter
    jv = np.geomspace(max(site.jv_low, 1e-6), site.jv_high, 4000)
    ucs = np.full_like(jv, site.ucs_center + site.ucs_range / 2)
    fpi_grid = fpi_blocky(jv, ucs)
    p_grid = penetration_rate(thrust_force(jv, diameter), fpi_grid, diameter)
    from_penetration = np.interp(penetration, p_grid, fpi_grid)
    measured = np.isfinite(thrust) & (thrust > 0)
    return np.where(measured, thrust / (diameter * penetration), from_penetration)


def _base_ground(site: SiteConfig, strokes: int) -> tuple[np.ndarray, float]:
    """Mean rotations per stroke of each of GROUND_EPISODES episodes of ``strokes`` strokes of
    the base site's ground, and Table 1's mean chance per stroke on it."""
    ground = site.with_overrides(strokes_per_episode=strokes)
    means, chances = [], []
    for k in range(GROUND_EPISODES):
        geology = generate_geology(ground, np.random.default_rng([GROUND_SEED, k]))
        means.append(float(np.mean(site.stroke_length / (geology.penetration / 1000.0))))
        chances.append(float(np.mean(blocky_failure_chance(geology.fpi))))
    return np.asarray(means), float(np.mean(chances))


def calibrate_stream(
    strokes: list[StreamStroke],
    tbm_id: str,
    base: SiteConfig | None = None,
    min_strokes: int = MIN_STROKES,
) -> Calibration:
    """Estimate the cutter life and the blocky break rate of one machine's stream."""
    site = base or SiteConfig()
    _check_stream(strokes, tbm_id, site, min_strokes)
    pairs = _pairs(strokes, tbm_id)
    rolling = site.rolling_distances
    with_p = [p for p in pairs if p.penetration is not None]
    notes: list[str] = []

    # Per pair: the cutters above 0 at the next stroke measure the wear (neither floored nor
    # broken). N and D of the pair's least squares, with and without the rotations.
    wear = np.stack([p.after_plan - p.reported for p in pairs])
    measured = np.stack([p.reported > 0.0 for p in pairs])
    rolling_num = (wear * rolling * measured).sum(axis=1)
    rolling_den = ((rolling**2) * measured).sum(axis=1)
    usable = rolling_den > 0
    if usable.sum() < min_strokes:
        raise CalibrationError(
            f"the stream of {tbm_id!r} has {int(usable.sum())} strokes with a cutter left above "
            f"0, fewer than {min_strokes}: no wear can be measured"
        )
    # Wear per metre of rolling in each stroke: rotations / cutter_life.
    per_stroke = np.where(usable, rolling_num / np.where(usable, rolling_den, 1.0), np.nan)
    if not np.nanmean(per_stroke) > 0:
        raise CalibrationError(
            f"the stream of {tbm_id!r} contradicts itself: its cutters do not wear (mean wear "
            f"per stroke {np.nanmean(per_stroke):.3g}); are the lives reported after each stroke?"
        )
    outermost = float(rolling[-1])
    wear_theta, wear_se = _ratio_estimate(rolling_num[usable], rolling_den[usable])
    wear_per_stroke = Estimate(
        wear_theta * outermost, (wear_theta - Z95 * wear_se) * outermost,
        (wear_theta + Z95 * wear_se) * outermost,
    )
    ground_means, table_chance = _base_ground(site, len(pairs))

    if len(with_p) >= min_strokes:
        method = "penetration"
        index = [k for k, p in enumerate(pairs) if p.penetration is not None]
        rotations = np.array([site.stroke_length / (pairs[k].penetration / 1000.0)
                              for k in index])
        k_i = rotations[:, None] * rolling[None, :]
        mask = measured[index]
        numerators = (wear[index] * k_i * mask).sum(axis=1)
        denominators = ((k_i**2) * mask).sum(axis=1)
        keep = denominators > 0
        theta, se = _ratio_estimate(numerators[keep], denominators[keep])
        life = Estimate(1.0 / theta, 1.0 / (theta + Z95 * se),
                        1.0 / (theta - Z95 * se) if theta > Z95 * se else math.inf)
        # The stroke's wear of each cutter by the fit, to tell a break from a wear-out; where
        # the penetration is missing, by the stroke's own measured wear.
        predicted = {k: per_stroke[k] * rolling for k in range(len(pairs)) if usable[k]}
        predicted.update({k: k_i[j] * theta for j, k in enumerate(index)})
        if len(with_p) < len(pairs):
            notes.append(f"{len(pairs) - len(with_p)} of {len(pairs)} strokes without penetration "
                         "left out of the life")
    else:
        method = "wear only"
        # The median, not the mean, of the streams' mean rotations: a stream's mean is skewed
        # (the rare near-massive ground takes many rotations), and the mean would put the life
        # too high for most streams.
        low_rot, mean_rotations, high_rot = np.quantile(ground_means, [0.025, 0.5, 0.975])
        life = Estimate(float(mean_rotations) / wear_theta, float(low_rot) / wear_theta,
                        float(high_rot) / wear_theta)
        predicted = {
            k: per_stroke[k] * rolling for k in range(len(pairs)) if usable[k]
        }
        notes.append(
            "no penetration in the stream: the life assumes the ground follows the base site's "
            f"model (a median of {mean_rotations:.0f} rotations per stroke); the wear per "
            "stroke is measured"
        )

    # Blocky breaks: reported, or a cutter at 0 that could not have worn out in the stroke.
    events, sizes, hit = 0, [], np.zeros(len(pairs), dtype=bool)
    for k, pair in enumerate(pairs):
        broken = set(pair.reported_broken)
        if k in predicted:
            at_zero = (pair.reported <= 0.0) & (pair.after_plan > 0.0)
            worn_out = pair.after_plan <= BREAK_MARGIN * predicted[k] + LIFE_TOLERANCE
            broken |= set(np.flatnonzero(at_zero & ~worn_out).tolist())
        if broken:
            events += 1
            hit[k] = True
            sizes.append(len(broken))
    rate = _poisson(events, len(pairs))
    if method == "penetration":
        # Table 1's chance of each stroke of this stream, from its own FPI: the rate against
        # the ground actually bored, not the base site's average ground.
        fpi = _stroke_fpi(
            np.array([pairs[k].penetration for k in index], dtype=np.float64),
            np.array([np.nan if pairs[k].thrust is None else pairs[k].thrust for k in index]),
            site,
        )
        chance = blocky_failure_chance(fpi)
        scale = _poisson(int(hit[index].sum()), float(chance.sum()))
        table_chance = float(chance.mean())
    else:
        scale = Estimate(rate.value / table_chance, rate.low / table_chance,
                         rate.high / table_chance)
        notes.append(
            "no penetration: blocky_rate_scale compares the break rate with Table 1's mean on "
            "the base site's ground"
        )
    calibrated = site.with_overrides(
        cutter_life=float(round(life.value)),
        blocky_rate_scale=float(min(round(scale.value, 3), 100.0)),
    )
    return Calibration(
        tbm_id=tbm_id,
        first_stroke=strokes[0].stroke,
        last_stroke=strokes[-1].stroke,
        pairs=len(pairs),
        pairs_with_penetration=len(with_p),
        method=method,
        cutter_life=life,
        wear_per_stroke=wear_per_stroke,
        blocky_events=events,
        blocky_events_per_stroke=rate,
        cutters_per_event=float(np.mean(sizes)) if sizes else 0.0,
        table_events_per_stroke=table_chance,
        blocky_rate_scale=scale,
        site=calibrated,
        notes=notes,
    )


def summary_lines(cal: Calibration) -> list[str]:
    life, wear = cal.cutter_life, cal.wear_per_stroke
    rate, scale = cal.blocky_events_per_stroke, cal.blocky_rate_scale
    return [
        f"{cal.tbm_id}: strokes {cal.first_stroke}..{cal.last_stroke}, {cal.pairs} consecutive "
        f"pairs, {cal.pairs_with_penetration} with penetration (method: {cal.method})",
        f"cutter_life: {life.value:,.0f} m (95% interval {life.low:,.0f} to {life.high:,.0f})",
        f"outermost cutter's wear per stroke: {wear.value:.5f} of a life (95% {wear.low:.5f} to "
        f"{wear.high:.5f})",
        f"blocky events: {cal.blocky_events}, {rate.value:.4f} per stroke (95% {rate.low:.4f} "
        f"to {rate.high:.4f}), "
        f"{cal.cutters_per_event:.2f} cutters each; Table 1 on this ground: "
        f"{cal.table_events_per_stroke:.4f}; blocky_rate_scale {scale.value:.3f} (95% "
        f"{scale.low:.3f} to {scale.high:.3f})",
        *cal.notes,
    ]


def write_site(cal: Calibration, path: Path, source: str) -> None:
    """The calibrated site as YAML (every field, as ``tbmsim.save_config`` writes it), with the
    estimates and their intervals as comments above."""
    header = [
        f"# site calibrated by python -m trainer calibrate on "
        f"{datetime.now(UTC).isoformat(timespec='seconds')}",
        f"# source: {source}",
        *(f"# {line}" for line in summary_lines(cal)),
    ]
    body = yaml.safe_dump(cal.site.model_dump(), sort_keys=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(header) + "\n" + body, encoding="utf-8")
    tmp.replace(path)


def run_calibrate(
    url: str, tbm_id: str, base: SiteConfig, out: Path, min_strokes: int = MIN_STROKES
) -> Calibration:
    if "://" not in url:
        raise CalibrationError(f"--feedback: {url!r} is not a database URL of the service")
    calibration = calibrate_stream(read_stream(url, tbm_id), tbm_id, base, min_strokes)
    write_site(calibration, out, _shown(url))
    return calibration


def _shown(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)
