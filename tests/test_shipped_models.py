"""The checkpoints in ``models/`` load as the service loads them, and the default one carries
the held-out comparison against the repo's best rule that the service and the page quote."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tbmsim.actions import decode
from tbmsim.checkpoint import scan_models
from tbmsim.policies import best_rule

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_every_shipped_checkpoint_loads():
    loaded, errors = scan_models(MODELS)
    assert errors == {}
    assert set(loaded) == {p.parent.name for p in MODELS.glob("*/manifest.json")}


def test_the_default_is_evaluated_against_todays_best_rule():
    loaded, _ = scan_models(MODELS)
    default = (MODELS / "DEFAULT").read_text(encoding="utf-8").strip()
    assert default in loaded
    checkpoint = loaded[default]
    paired = checkpoint.manifest.evaluation["paired_difference"]
    rule = best_rule(config=checkpoint.site_config)
    assert paired["versus"] == rule.name and paired["n"] >= 100
    # It answers a request the way the service asks it: observe, predict, decode.
    life = np.ones(checkpoint.n_cutters)
    life[-1] = 0.0
    plan = decode(checkpoint.predict(checkpoint.observe(life)), checkpoint.n_cutters)
    assert checkpoint.n_cutters - 1 in plan.replace  # the broken outer cutter is renewed
    assert decode(checkpoint.predict(checkpoint.observe(np.ones(checkpoint.n_cutters)))).is_empty
