"""research.experiments.oracle_gap: the loss breakdown adds up to the reward lost, the planner's
plan replays as a policy, and the doc section is replaced in place."""

import pytest

from research.experiments.oracle_gap import PlanReplay, breakdown, write_section
from tbmsim import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import run_episode
from tbmsim.oracle import OracleSettings, plan_episode
from tbmsim.policies import best_rule

SHORT = SiteConfig(strokes_per_episode=120)


def test_breakdown_adds_up_and_the_plan_replays_as_a_policy():
    env = CutterChangingEnv(config=SHORT)
    result = plan_episode(4, SHORT, OracleSettings(window=60, bound_iterations=0))
    for policy in (best_rule(config=SHORT), PlanReplay(result.plans)):
        record = run_episode(policy, env, 4, keep_infos=True)
        b = breakdown(record, SHORT)
        costs = b["delta"] + b["span"] + b["replacement"] + b["movement"] + b["broken"]
        assert b["lost"] == pytest.approx(costs, abs=1e-9)
        assert 0 <= b["wear_only_entries"] <= b["entries"]
    assert record.total_reward == pytest.approx(result.reward, abs=1e-9)


def test_write_section_replaces_in_place_or_appends(tmp_path):
    doc = tmp_path / "results.md"
    doc.write_text("# head\n")
    write_section(doc, "<!-- begin oracle-gap -->\nv1\n<!-- end oracle-gap -->\n")
    doc.write_text(doc.read_text() + "\n## after\n")
    write_section(doc, "<!-- begin oracle-gap -->\nv2\n<!-- end oracle-gap -->\n")
    text = doc.read_text()
    assert text.startswith("# head\n") and "v2" in text and "v1" not in text
    assert text.endswith("## after\n")


def test_lp_bound_is_above_the_planner_and_proves_it_optimal_on_a_short_episode():
    from research.experiments.oracle_lp_check import lp_bound

    config = SiteConfig(strokes_per_episode=40)
    result = plan_episode(2_000_000, config, OracleSettings(window=40, bound_iterations=0))
    lp, _ = lp_bound(config, 2_000_000)
    assert lp >= result.reward - 1e-9
    assert lp == pytest.approx(result.reward, abs=1e-6)


def test_moves_check_only_keeps_moves_that_gain_and_its_plan_replays():
    from research.experiments.oracle_moves_check import improve_with_moves
    from tbmsim.oracle import replay

    result = plan_episode(4, SHORT, OracleSettings(window=60, bound_iterations=0))
    plans, reward, trials, kept = improve_with_moves(SHORT, 4, result.plans, result.reward)
    assert reward >= result.reward and trials > 0
    assert replay(SHORT, 4, plans) == pytest.approx(reward, abs=1e-9)
    assert sum(len(p.moves) for p in plans) == kept


def _stub_parts(monkeypatch):
    """Stand-ins for the planner's and the baselines' parts of a row (a default-site episode
    takes a minute): each records the seeds it was asked for."""
    from research.experiments import oracle_gap

    planned, replayed = [], []
    zero = dict.fromkeys((*oracle_gap.LOSS_KEYS, "lost", "reward"), 0.0)

    def oracle_part(seed, config, settings, env):
        planned.append(seed)
        return {"seed": seed, "reward": 990.0 + seed % 7, "best_rule_reward": 989.0,
                "upper_bound": 991.0 + seed % 7, "gap": 1.0, "best_rule": "rule",
                "seconds": 1.0, "passes": [989.5], "oracle": zero}

    def baseline_part(row, config, env, rule, agent):
        replayed.append(row["seed"])
        return {"model_reward": 989.0 + row["seed"] % 3, "model_seconds": 0.1,
                "rule": zero, "model": zero}

    monkeypatch.setattr(oracle_gap, "_oracle_part", oracle_part)
    monkeypatch.setattr(oracle_gap, "_baseline_part", baseline_part)
    return planned, replayed


def test_resume_plans_only_the_missing_seeds_and_keeps_every_row(tmp_path, monkeypatch):
    import json

    from research.experiments.oracle_gap import main

    planned, replayed = _stub_parts(monkeypatch)
    out = tmp_path / "gap.json"
    rows = tmp_path / "gap.rows.jsonl"
    first = ["--episodes", "3", "--seed", "10", "--bound-iterations", "5", "--out", str(out)]
    main(first)
    assert planned == [10, 11, 12] and len(rows.read_text().splitlines()) == 3
    earlier = json.loads(out.read_text())
    # Extended to 5 seeds: 10..12 kept from the report; the model is the same, not replayed.
    planned.clear()
    replayed.clear()
    main(["--episodes", "5", "--seed", "10", "--bound-iterations", "5", "--resume",
          "--out", str(out)])
    report = json.loads(out.read_text())
    assert planned == [13, 14] and replayed == [13, 14]
    assert [r["seed"] for r in report["per_seed"]] == [10, 11, 12, 13, 14]
    assert report["per_seed"][:3] == earlier["per_seed"]
    assert [r["seed"] for r in report["reused"]] == [10, 11, 12]
    assert {r["command"] for r in report["reused"]} == {earlier["command"]}
    assert report["seeds"] == [10, 14] and report["oracle_minus_rule"]["n"] == 5
    # Cut short: rows appended as they finish are kept from the JSONL file alone, and the
    # report's list of reused rows still names the command that planned them.
    out.unlink()
    planned.clear()
    main(["--episodes", "6", "--seed", "10", "--bound-iterations", "5", "--resume",
          "--out", str(out)])
    report = json.loads(out.read_text())
    assert planned == [15] and len(report["per_seed"]) == 6
    assert [r["seed"] for r in report["reused"] if r["command"] == earlier["command"]] == [
        10, 11, 12]
    # Other planner settings: nothing is kept.
    planned.clear()
    main(["--episodes", "2", "--seed", "10", "--bound-iterations", "6", "--resume",
          "--out", str(out)])
    assert planned == [10, 11]


def test_resume_replays_the_baselines_of_rows_played_with_another_model(tmp_path, monkeypatch):
    import json

    from research.experiments.oracle_gap import main

    planned, replayed = _stub_parts(monkeypatch)
    out = tmp_path / "gap.json"
    args = ["--episodes", "2", "--seed", "10", "--bound-iterations", "5", "--out", str(out)]
    main(args)
    report = json.loads(out.read_text())
    report["model_fingerprint"] = "0" * 64  # as if the model had been retrained since
    out.write_text(json.dumps(report))
    (tmp_path / "gap.rows.jsonl").write_text("")
    planned.clear()
    replayed.clear()
    main([*args, "--resume"])
    assert planned == [] and replayed == [10, 11]
