"""Simulated TBM streams for the calibrate tests: a machine bores one episode of a site with
known parameters, the operator follows a rule, and its strokes are stored in the service's
tables as the service stores them (a ledger row per stroke, the feedback on it)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tbmsim.actions import Plan, moves_to_json
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.policies import ThresholdRule


@dataclass
class SimulatedStroke:
    stroke: int
    life: list[float]
    blocky_broken: list[int]
    penetration: float | None
    thrust: float | None
    plan: Plan
    true_broken: list[int] = field(default_factory=list)


def simulate_stream(
    site: SiteConfig, seed: int, strokes: int, *, penetration: bool = True, thrust: bool = True,
    first: int = 0, replace_below: float = 0.5,
) -> list[SimulatedStroke]:
    """``strokes`` requests of one machine: the lives after the stroke before (float32, as the
    environment observes them), its blocky breaks and penetration, then the plan of an operator
    who enters when a cutter is at 0 and renews every cutter below ``replace_below``."""
    env = CutterChangingEnv(site.with_overrides(strokes_per_episode=strokes))
    rule = ThresholdRule(x=0.0, k=0, y=replace_below)
    life, _ = env.reset(seed=seed)
    out: list[SimulatedStroke] = []
    info: dict = {}
    for k in range(strokes):
        plan = rule(life)
        broken = [int(i) for i in info.get("blocky_broken", [])]
        out.append(SimulatedStroke(
            stroke=first + k,
            life=[float(v) for v in life],
            blocky_broken=broken,
            penetration=float(info["penetration"]) if penetration and info else None,
            thrust=float(info["thrust"]) if penetration and thrust and info else None,
            plan=plan,
            true_broken=broken,
        ))
        life, _, _, _, info = env.step_plan(plan)
    return out


def store_stream(url: str, tbm_id: str, stream: list[SimulatedStroke], *,
                 report_broken: bool = True, decisions: bool = True) -> None:
    """The stream as rows of the service's tables (migrated to head first)."""
    from app.db.models import Feedback, Recommendation, new_recommendation_id, utc_now
    from app.db.session import Database

    database = Database(url)
    try:
        database.migrate()
        with database.writing() as session:
            for s in stream:
                plan = {"replace": list(s.plan.replace), "move": moves_to_json(s.plan.moves)}
                rec = Recommendation(
                    id=new_recommendation_id(), created_at=utc_now(), tbm_id=tbm_id,
                    stroke=s.stroke, model_id="m", algorithm="TD3", cutter_life=s.life,
                    blocky_broken=s.blocky_broken if report_broken else [],
                    estimated_reward=0.0, do_nothing_reward=0.0, q_value=None,
                    baseline={"recommended_source": "model"}, warnings=[], request={},
                    penetration=s.penetration, thrust=s.thrust, **plan,
                )
                session.add(rec)
                if decisions:
                    session.add(Feedback(recommendation_id=rec.id, decision="accepted"))
    finally:
        database.dispose()


def mean_penetration(stream: list[SimulatedStroke]) -> float:
    return float(np.mean([s.penetration for s in stream if s.penetration is not None]))
