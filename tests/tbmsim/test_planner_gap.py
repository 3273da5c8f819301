"""bench/planner.py gap: the fraction of the oracle's gap closed, with its intervals."""

from __future__ import annotations

import numpy as np
from bench_support import planner_bench


def test_the_fraction_is_the_ratio_of_paired_means_with_intervals_around_it():
    bench = planner_bench()
    rng = np.random.default_rng(0)
    rule = 988 + rng.normal(0, 2, size=20)
    oracle = rule + 0.8 + rng.normal(0, 0.2, size=20)
    policy = rule + 0.2 + rng.normal(0, 0.1, size=20)
    f = bench._fraction(policy, oracle, rule, resamples=2000, seed=0)
    expected = (policy - rule).mean() / (oracle - rule).mean()
    assert abs(f["fraction"] - expected) < 1e-12
    assert f["bootstrap_low"] < f["fraction"] < f["bootstrap_high"]
    assert f["delta_low"] < f["fraction"] < f["delta_high"]
    # The two intervals agree roughly on a well-behaved ratio.
    width = f["bootstrap_high"] - f["bootstrap_low"]
    assert abs(width - (f["delta_high"] - f["delta_low"])) < 0.05
    # Seeded: the same call gives the same interval.
    assert bench._fraction(policy, oracle, rule, resamples=2000, seed=0) == f
    # The policy that is the oracle closes all of it, the rule none.
    assert abs(bench._fraction(oracle, oracle, rule, 100, 0)["fraction"] - 1) < 1e-12
    assert bench._fraction(rule, oracle, rule, 100, 0)["fraction"] == 0


def test_gap_report_uses_every_oracle_seed_and_the_first_ones_apart(tmp_path):
    import json

    bench = planner_bench()
    rng = np.random.default_rng(1)
    seeds = list(range(100, 106))
    rule = 988 + rng.normal(0, 2, size=len(seeds))
    oracle = rule + 0.8 + rng.normal(0, 0.2, size=len(seeds))
    planner = rule + 0.2 + rng.normal(0, 0.1, size=len(seeds))
    model = rule + 0.05 + rng.normal(0, 0.1, size=len(seeds))
    oracle_file = tmp_path / "oracle.json"
    oracle_file.write_text(json.dumps({
        "command": "python -m research.experiments.oracle_gap --episodes 6",
        "reused": [{"seed": 100, "command": "earlier"}],
        "per_seed": [{"seed": s, "reward": o, "best_rule_reward": r}
                     for s, o, r in zip(seeds, oracle, rule, strict=True)],
    }))
    rows = [{"seed": s, "rule": {"reward": r}, "model": {"reward": m},
             "planner": {"reward": p}} for s, r, m, p in zip(seeds, rule, model, planner,
                                                            strict=True)]
    # The compare run covers more seeds than the oracle: only the oracle's count.
    rows.append({"seed": 999, "rule": {"reward": 0.0}, "model": {"reward": 0.0},
                 "planner": {"reward": 0.0}})
    interval = {"mean": 0.0, "low": 0.0, "high": 0.0}
    compare = tmp_path / "compare.json"
    compare.write_text(json.dumps({
        "command": "compare", "created_at": "t", "model": "m",
        "planner": {"futures": 8, "horizon": 10, "terminal_price": 2, "margin_se": 2},
        "best_rule": "r", "episodes": 7, "seeds": [100, 999], "planner_minus_rule": interval,
        "planner_minus_model": interval, "model_minus_rule": interval,
        "decision_seconds": {"p50": 0.0, "p99": 0.0}, "per_seed": rows,
    }))
    parser_args = ["gap", str(compare), "--oracle", str(oracle_file), "--first", "4",
                   "--resamples", "200"]
    import argparse

    args = argparse.Namespace(compare=[compare], oracle=oracle_file, first=4, resamples=200,
                              bootstrap_seed=0, oracle_narrowed=None)
    report = bench.gap_report(args, " ".join(parser_args))
    assert report["oracle_episodes"] == 6 and report["oracle_seeds"] == [100, 105]
    assert report["oracle_reused"] == [{"seed": 100, "command": "earlier"}]
    assert report["first_seeds"] == [100, 103]
    (entry,) = report["policies"]
    assert entry["planner_gap_fraction"]["n"] == 6
    assert abs(entry["planner_gap_fraction"]["fraction"]
               - (planner - rule).sum() / (oracle - rule).sum()) < 1e-12
    first = entry["planner_gap_fraction_first"]
    assert first["n"] == 4
    assert abs(first["fraction"] - (planner - rule)[:4].sum() / (oracle - rule)[:4].sum()) < 1e-12
    assert entry["model_gap_fraction_first"]["n"] == 4
    text = bench.gap_markdown(report, [], None)
    assert "6 held-out seeds 100..105" in text and "first seeds 100..103" in text


def test_gap_report_against_the_oracle_with_moves_as_well(tmp_path):
    import argparse
    import json

    import pytest

    bench = planner_bench()
    seeds = [7, 8, 9]
    rule = np.array([988.0, 987.0, 989.0])
    oracle = rule + np.array([0.8, 0.6, 1.0])
    narrowed = oracle + np.array([0.1, 0.2, 0.0])
    planner = rule + np.array([0.4, 0.2, 0.3])
    oracle_file = tmp_path / "oracle.json"
    oracle_file.write_text(json.dumps({
        "command": "oracle",
        "per_seed": [{"seed": s, "reward": o, "best_rule_reward": r}
                     for s, o, r in zip(seeds, oracle, rule, strict=True)],
    }))
    narrowed_file = tmp_path / "narrowed.json"
    narrowed_rows = [{"seed": s, "oracle": o, "narrowed": m}
                     for s, o, m in zip(seeds, oracle, narrowed, strict=True)]
    narrowed_file.write_text(json.dumps({"command": "narrow", "per_seed": narrowed_rows}))
    interval = {"mean": 0.0, "low": 0.0, "high": 0.0}
    compare = tmp_path / "compare.json"
    compare.write_text(json.dumps({
        "command": "compare", "created_at": "t", "model": "m",
        "planner": {"futures": 8, "horizon": 10, "terminal_price": 2, "margin_se": 2,
                    "narrow_span": True},
        "best_rule": "r", "episodes": 3, "seeds": [7, 9], "planner_minus_rule": interval,
        "planner_minus_model": interval, "model_minus_rule": interval,
        "decision_seconds": {"p50": 0.0, "p99": 0.0},
        "per_seed": [{"seed": s, "rule": {"reward": r}, "model": {"reward": r},
                      "planner": {"reward": p}} for s, r, p in zip(seeds, rule, planner,
                                                                   strict=True)],
    }))
    args = argparse.Namespace(compare=[compare], oracle=oracle_file, first=0, resamples=100,
                              bootstrap_seed=0, oracle_narrowed=narrowed_file)
    report = bench.gap_report(args, "gap")
    (entry,) = report["policies"]
    # The higher ceiling: the same gain is a smaller share of it.
    assert entry["planner_gap_fraction"]["fraction"] == pytest.approx(0.9 / 2.4)
    assert entry["planner_gap_fraction_narrowed"]["fraction"] == pytest.approx(0.9 / 2.7)
    text = bench.gap_markdown(report, [], None)
    assert "spans narrowed by moves" in text and "33.3%" in text
    # Rows of another oracle run are refused, not mixed in.
    narrowed_rows[1]["oracle"] += 0.5
    narrowed_file.write_text(json.dumps({"command": "narrow", "per_seed": narrowed_rows}))
    with pytest.raises(SystemExit, match="seed 8"):
        bench.gap_report(args, "gap")
