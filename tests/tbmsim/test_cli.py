import json
import subprocess
import sys

from tbmsim.__main__ import main


def test_evaluate_rules_prints_table(capsys):
    assert main(["evaluate-rules", "--episodes", "2", "--seed", "5"]) == 0
    out = capsys.readouterr().out
    assert "| policy | mean reward |" in out
    assert "threshold(" in out and "never_act" in out


def test_evaluate_rules_json(capsys):
    assert main(["evaluate-rules", "--episodes", "1", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["policy"].split("(")[0] for r in rows} >= {"never_act", "threshold"}


def test_bad_site_file_is_one_line_and_non_zero(tmp_path):
    site = tmp_path / "site.yaml"
    site.write_text("alpha: 0.5\n")
    proc = subprocess.run(
        [sys.executable, "-m", "tbmsim", "evaluate-rules", "--episodes", "1", "--site", str(site)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "must sum to 1" in lines[0]


def test_bad_argument_exits_non_zero(capsys):
    try:
        main(["evaluate-rules", "--episodes", "0"])
    except SystemExit as exit_:
        assert exit_.code == 2
    assert "must be at least 1" in capsys.readouterr().err


def test_tune_rules_writes_settings(tmp_path, monkeypatch):
    from tbmsim import SiteConfig, rules_tuning
    from tbmsim.policies import ThresholdRule, best_rule

    monkeypatch.setitem(rules_tuning.RULE_GRIDS, "threshold", {"y": [0.4, 0.5]})
    best = rules_tuning.tune_rules(SiteConfig(strokes_per_episode=100), 2, 0, kinds=["threshold"])
    assert best["threshold"]["params"]["y"] in (0.4, 0.5)
    out = tmp_path / "rules.yaml"
    rules_tuning.write_rule_settings(
        best, out, config=SiteConfig(), episodes=2, seed=0, command="test"
    )
    assert best_rule(out) == ThresholdRule(**best["threshold"]["params"])


def test_plot_writes_pngs(tmp_path, capsys):
    assert main(["plot", "--seed", "3", "--out", str(tmp_path), "--last", "200"]) == 0
    for name in ("geology_seed3.png", "episode_seed3.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
