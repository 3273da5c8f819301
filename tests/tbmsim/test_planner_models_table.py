"""bench/planner.py models and families: the tables of the planner measured with each model,
read from the model folders' planner_evaluation.json."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bench_support import planner_bench

from tbmsim.checkpoint import read_planner_evaluation

ROOT = Path(__file__).resolve().parents[2]


def test_the_models_table_has_one_row_per_measured_model_with_its_numbers():
    bench = planner_bench()
    folders = sorted(f.parent for f in (ROOT / "models").glob("*/planner_evaluation.json"))
    assert folders
    text = bench.models_markdown(folders, "python bench/planner.py models")
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    assert len(rows) == len(folders)
    for folder, row in zip(folders, rows, strict=True):
        e = read_planner_evaluation(folder)
        p = e.planner_minus_rule
        assert row.startswith(f"| `{e.model_id}` |")
        assert f"{p.mean:+.3f} [{p.ci95_low:+.3f}, {p.ci95_high:+.3f}]" in row
        assert f"{e.overruled} / {e.decisions}" in row


def test_families_pairs_a_held_out_run_per_seed_and_refuses_the_same_settings(tmp_path):
    bench = planner_bench()
    measured = ROOT / "models" / "critic-plan-0" / "planner_evaluation.json"
    evaluation = json.loads(measured.read_text(encoding="utf-8"))
    same = tmp_path / "planner_evaluation_fixed_families_critic-plan-0.json"
    same.write_text(json.dumps(evaluation), encoding="utf-8")
    with pytest.raises(SystemExit, match="measured the same families"):
        bench.families_markdown([], [same], "families")
    # Other families, the same per-seed rewards: a gain of exactly 0 on every seed.
    evaluation["planner"]["horizons"] = [1.0, 2.0]
    other = tmp_path / "other.json"
    other.write_text(json.dumps(evaluation), encoding="utf-8")
    text = bench.families_markdown([], [other], "families")
    (row,) = [line for line in text.splitlines() if line.startswith("| `critic-plan-0`")]
    assert row.endswith("| +0.000 [+0.000, +0.000] |")
