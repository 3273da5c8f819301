"""Tiny runs and a two-trial study, trained with the trainer's own CLI on a 5-cutter, 50-stroke
site, and one report made from all of them (shared by the report tests)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from tbmsim.config import SiteConfig, save_config
from trainer.__main__ import main

torch.set_num_threads(1)

STROKES = 50
EPISODES = 2
STROKE_RANGE = (5, 30)
COMMON = ["--set", "net_arch=[16]", "--timesteps", "300", "--eval-every", "100",
          "--eval-episodes", "1"]
TD3 = ["--preset", "cpu-td3", "--set", "critic_arch=[16]", "--set", "learning_starts=50"]
PPO = ["--preset", "cpu-ppo", "--set", "n_steps=50", "--set", "batch_size=25"]


@dataclass
class Sources:
    runs: Path
    td3: Path
    ppo: Path
    storage: str
    study: str
    strokes: int = STROKES
    """Strokes per episode of the tiny site."""
    episodes: int = EPISODES
    """Episodes of the report's action map."""
    stroke_range: tuple[int, int] = STROKE_RANGE
    """--strokes of the report's episode figures."""


@pytest.fixture(scope="session")
def sources(tmp_path_factory) -> Sources:
    root = tmp_path_factory.mktemp("report-sources")
    site = root / "site.yaml"
    save_config(SiteConfig(cutterhead_diameter=1.0, strokes_per_episode=STROKES), site)
    runs = root / "runs"
    for model_id, preset, extra in (("td3-tiny", TD3, ["--seeds", "2"]),
                                    ("ppo-tiny", PPO, [])):
        assert main(["train", *preset, *COMMON, *extra, "--site", str(site),
                     "--test-episodes", "0", "--out", str(runs), "--model-id", model_id,
                     "--quiet"]) == 0
    storage = f"sqlite:///{root / 'optuna.db'}"
    assert main(["optimize", *TD3, "--set", "net_arch=[16]", "--site", str(site),
                 "--storage", storage, "--study", "tiny-td3", "--trials", "2",
                 "--timesteps", "200", "--eval-every", "100", "--eval-episodes", "1",
                 "--output", str(root / "tiny-td3.yaml"), "--quiet"]) == 0
    return Sources(runs, runs / "td3-tiny", runs / "ppo-tiny", storage, "tiny-td3")


@pytest.fixture(scope="session")
def report(sources, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "out"
    lo, hi = STROKE_RANGE
    assert main(["report", str(sources.runs), "--study", sources.study, "--storage",
                 sources.storage, "--out", str(out), "--episodes", str(EPISODES),
                 "--strokes", f"{lo}:{hi}", "--model", str(sources.td3)]) == 0
    return out
