"""``research.experiments.plot_curve``: runs' validation curves against the rules' scores."""

from __future__ import annotations

import json

from research.experiments.plot_curve import main


def _run(folder, seed: int) -> None:
    folder.mkdir()
    summary = {"seed": seed, "site_overrides": {"strokes_per_episode": 30},
               "validation_seeds": [1_000_000, 1]}
    curve = [{"phase": "bc", "steps": 100, "wall_s": 6.0, "validation": 29.0},
             {"phase": "dagger", "steps": 200, "wall_s": 12.0, "validation": 29.5}]
    (folder / "summary.json").write_text(json.dumps(summary))
    (folder / "curve.json").write_text(json.dumps(curve))


def test_the_curve_is_drawn_against_the_best_rule(tmp_path, capsys):
    _run(tmp_path / "clone-rp-0", 0)
    _run(tmp_path / "distill-0", 0)
    out = tmp_path / "curve.png"
    main([str(tmp_path / "clone-rp-0"), str(tmp_path / "distill-0"), "--best-rule",
          "--title", "t", "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    references = json.loads(capsys.readouterr().out)["references"]
    assert set(references) == {
        "threshold rule", "urgency(horizon=50, urgency=4, span_bonus=25) (best rule)"
    }


def test_a_critic_runs_wall_time_counts_from_its_critics_labelling(tmp_path):
    from research.experiments.plot_curve import critic_wall_s

    (tmp_path / "critic").mkdir()
    (tmp_path / "critic" / "summary.json").write_text(json.dumps({"wall_s": 240.5}))
    command = ["python", "-m", "research.distill", "--critic", str(tmp_path / "critic")]
    assert critic_wall_s({"command": command}) == 240.5
    assert critic_wall_s({"command": ["python", "-m", "research.distill"]}) == 0.0
    _run(tmp_path / "critic-plan-0", 0)
    summary = json.loads((tmp_path / "critic-plan-0" / "summary.json").read_text())
    (tmp_path / "critic-plan-0" / "summary.json").write_text(
        json.dumps({**summary, "command": command})
    )
    out = tmp_path / "curve.png"
    main([str(tmp_path / "critic-plan-0"), "--critic-cost", "--best-rule", "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
