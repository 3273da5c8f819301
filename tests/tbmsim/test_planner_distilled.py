"""bench/planner.py distilled: a planner-taught model paired with a stored compare run."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
from bench_support import planner_bench

ROOT = Path(__file__).resolve().parents[2]
COMPARE = ROOT / "bench" / "results" / "planner_compare_ground.json"


def _args(model: str, compare: Path) -> argparse.Namespace:
    return argparse.Namespace(models=[model], compare=compare)


def test_the_compare_runs_own_model_keeps_nothing_and_matches_the_run():
    """critic-plan-0 as the 'taught' model: its reward minus itself is 0 on every seed, and its
    difference from the rule is its manifest's, so the pairing reads the right rewards."""
    bench = planner_bench()
    report = bench.distilled_report(_args("critic-plan-0", COMPARE), "test")
    run = json.loads(COMPARE.read_text())
    assert report["episodes"] == 100 and report["seeds"] == [2000000, 2000099]
    (taught,) = report["models"]
    assert taught["model_minus_compare_model"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert taught["kept_of_gain_over_compare_model"] == pytest.approx(0.0, abs=1e-9)
    assert taught["model_minus_rule"]["mean"] == pytest.approx(run["model_minus_rule"]["mean"])
    assert taught["model_minus_planner"]["mean"] == pytest.approx(
        -run["planner_minus_model"]["mean"])
    assert report["planner_minus_compare_model"]["mean"] == pytest.approx(
        run["planner_minus_model"]["mean"])
    text = bench.distilled_markdown(report)
    assert text.startswith("<!-- begin planner-distil -->")
    assert text.rstrip().endswith("<!-- end planner-distil -->")


def test_a_compare_run_whose_rule_rewards_differ_is_refused(tmp_path):
    bench = planner_bench()
    run = json.loads(COMPARE.read_text())
    for k, row in enumerate(run["per_seed"]):
        row["rule"]["reward"] += 0.01 * (k % 3)  # not the rule the trainer evaluated
    shifted = tmp_path / "shifted.json"
    shifted.write_text(json.dumps(run))
    with pytest.raises(SystemExit, match="does not match the compare run"):
        bench.distilled_report(_args("critic-plan-0", shifted), "test")
    run = json.loads(COMPARE.read_text())
    run["per_seed"] = run["per_seed"][:50]
    short = tmp_path / "short.json"
    short.write_text(json.dumps(run))
    with pytest.raises(SystemExit, match="evaluated on 100 seeds"):
        bench.distilled_report(_args("critic-plan-0", short), "test")
