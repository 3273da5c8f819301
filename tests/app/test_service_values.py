"""The service's critic values come from the numpy plan critic
(``tbmsim.checkpoint.networks.PlanCritic``): on the shipped default the advisor advises the same
plans, with the same warnings, as with the torch critic, and the values agree to float32
rounding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from app.services.advisor import Advisor
from tbmsim.actions import encode_targets
from tbmsim.checkpoint import load_checkpoint
from tbmsim.checkpoint.loading import Checkpoint

MODELS = Path(__file__).resolve().parents[2] / "models"


def _states(n_cutters: int, count: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lives = rng.random((count, n_cutters))
    lives[lives < 0.05] = 0.0  # entry states, where the critics are asked
    return list(lives)


def test_the_advisor_decides_as_with_the_torch_critic(monkeypatch):
    default_model = load_checkpoint(MODELS / (MODELS / "DEFAULT").read_text().strip())

    def torch_plan_values(self, observation, plans):
        n = self.n_cutters
        targets = np.stack([plan.to_targets(n) for plan in plans])
        actions = torch.as_tensor(encode_targets(targets))
        obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)).unsqueeze(0)
        with torch.inference_mode():
            values = self._networks.critic_forward(
                torch.cat([obs.expand(len(plans), -1), actions], 1)
            )
        return [float(v) for v in values.reshape(-1)]

    advisor = Advisor()
    states = _states(default_model.n_cutters, 60, seed=4)
    ours = [advisor.advise(default_model, life, [], None) for life in states]
    monkeypatch.setattr(Checkpoint, "plan_values", torch_plan_values)
    theirs = [advisor.advise(default_model, life, [], None) for life in states]
    for a, b in zip(ours, theirs, strict=True):
        assert a.model_plan.plan == b.model_plan.plan
        assert a.recommended_source == b.recommended_source
        assert a.warnings == b.warnings
        assert a.values is not None and b.values is not None
        np.testing.assert_allclose(
            [a.values.model, a.values.baseline, a.values.do_nothing],
            [b.values.model, b.values.baseline, b.values.do_nothing],
            rtol=1e-5,
            atol=1e-5,
        )
