"""``research.experiments.evaluate_checkpoint``: a checkpoint on a changed site, through its own
observation features, paired against the rules."""

from __future__ import annotations

import json
from pathlib import Path

from research.experiments.evaluate_checkpoint import main

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "critic-plan-0"


def test_a_feature_checkpoint_is_evaluated_through_its_observation(tmp_path):
    out = tmp_path / "code.json"
    main([str(DEFAULT_MODEL), "--episodes", "2", "--bearing-check-mode", "code", "--out", str(out)])
    report = json.loads(out.read_text())
    assert report["site_overrides"] == {"bearing_check_mode": "code"}
    assert report["agent"]["policy"] == "critic-plan-0"
    # It reproduces the urgency rule: on two episodes the paired difference is tiny.
    paired = report["paired_agent_minus"]["urgency(horizon=50, urgency=4, span_bonus=25)"]
    assert abs(paired["mean"]) < 0.5
