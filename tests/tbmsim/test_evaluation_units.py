"""A site engineer's units (issue 14): entries, cutters changed, downtime and cutter cost per km
of advance, from the evaluation of whole episodes."""

from __future__ import annotations

import pytest

from tbmsim.config import SiteConfig
from tbmsim.evaluation import evaluate, per_km_figures
from tbmsim.policies import make_rule


def test_per_km_figures_by_hand():
    site = SiteConfig(entry_minutes=25, cutter_change_minutes=75, cutter_price=2000)
    # 1000 strokes of 1.8 m: 1.8 km. 54 entries and 0.54 cutters per stroke (540 cutters).
    figures = per_km_figures(54.0, 0.54, 1000, site)
    assert figures["entries_per_km"] == pytest.approx(30.0)
    assert figures["cutters_changed_per_km"] == pytest.approx(300.0)
    assert figures["downtime_hours_per_km"] == pytest.approx((30 * 25 + 300 * 75) / 60)
    assert figures["cutter_cost_per_km"] == pytest.approx(600_000.0)
    unpriced = per_km_figures(54.0, 0.54, 1000, SiteConfig())
    assert unpriced["downtime_hours_per_km"] is None and unpriced["cutter_cost_per_km"] is None


def test_an_evaluation_counts_its_episodes_per_km():
    site = SiteConfig(cutterhead_diameter=1.0, strokes_per_episode=40, stroke_length=2.0,
                      entry_minutes=30, cutter_change_minutes=60)
    rule = make_rule("replace_broken", site)
    result = evaluate(rule, site, episodes=3, seed=0)
    figures = result.per_km(site)
    km = 40 * 2.0 / 1000
    assert figures["entries_per_km"] == pytest.approx(sum(result.entries) / 3 / km)
    changed = (sum(result.replaced_per_stroke) + sum(result.moved_per_stroke)) / 3 * 40 / km
    assert figures["cutters_changed_per_km"] == pytest.approx(changed)
    assert figures["downtime_hours_per_km"] == pytest.approx(
        (figures["entries_per_km"] * 30 + changed * 60) / 60
    )
