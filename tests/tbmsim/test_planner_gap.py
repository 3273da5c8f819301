"""bench/planner.py gap: the fraction of the oracle's gap closed, with its intervals."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_planner", ROOT / "bench" / "planner.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_fraction_is_the_ratio_of_paired_means_with_intervals_around_it():
    bench = _bench()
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
