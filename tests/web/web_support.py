"""A tiny models folder and a real uvicorn on loopback, for the page's tests and screenshot.

The checkpoints follow tests/app/conftest.py: SB3 TD3 agents whose actor ignores its input and
always proposes the same plan, so what the page must draw is known in advance.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from service_fixtures import SpacesOnly, free_port
from stable_baselines3 import TD3

from tbmsim.config import SiteConfig
from trainer.agents import save_checkpoint

REPO = Path(__file__).resolve().parents[2]
DEFAULT_N = SiteConfig().n_cutters
# The plan of the "fixed" model: replace cutter 40, move 30 -> 12 and 22 -> 5.
FIXED_TARGETS = {40: 40, 30: 12, 22: 5}
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def fixed_plan_model(targets: dict[int, int], n: int = DEFAULT_N) -> TD3:
    model = TD3("MlpPolicy", SpacesOnly(n), policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    last = model.policy.actor.mu[-2]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-5.0)
        for cutter, target in targets.items():
            last.bias[cutter * n + target] = 5.0
    return model


def manifest_fields(model_id: str, site: SiteConfig | None = None) -> dict:
    return {
        "model_id": model_id,
        "net_arch": [16],
        "activation": "relu",
        "site_config": (site or SiteConfig()).model_dump(),
        "preset": {"algorithm": "TD3", "net_arch": [16]},
        "preset_name": "test-tiny",
        "seeds": [0],
        "timesteps": 200,
        "validation": {"mean_reward": 812.5, "episodes": 3},
    }


# Shaped like trainer.evaluate.evaluate_checkpoint's output; the numbers are made up for the
# models view and say nothing about these tiny agents.
EVALUATION = {
    "seed": 3000000,
    "episodes": 3,
    "strokes_per_episode": 1000,
    "evaluated_at": "2026-12-12T10:00:00+00:00",
    "model": {"policy": "fixed (TD3)", "mean_reward": 901.25, "std_reward": 4.0,
              "min_reward": 897.0, "replaced_per_stroke": 0.05, "moved_per_stroke": 1.2,
              "broken_per_stroke": 1.1, "entries": 50.0, "bearing_failures": 0.0},
    "rules": [
        {"policy": "rule-threshold", "mean_reward": 870.5, "std_reward": 6.0,
         "min_reward": 861.0, "replaced_per_stroke": 0.4, "moved_per_stroke": 0.0,
         "broken_per_stroke": 1.2, "entries": 40.0, "bearing_failures": 0.0},
    ],
    "best_rule": "rule-threshold",
    "paired_difference": {"versus": "rule-threshold", "mean": 30.75, "ci95_low": 20.5,
                          "ci95_high": 41.0, "n": 3, "per_seed": [30.0, 31.0, 31.25]},
    "command": ["python", "-m", "trainer", "evaluate"],
}

# A held-out test the best rule wins: the whole interval of model minus rule is below 0.
EVALUATION_BELOW_RULE = {
    **EVALUATION,
    "model": {**EVALUATION["model"], "policy": "lagging (TD3)", "mean_reward": 860.25,
              "min_reward": 852.0},
    "paired_difference": {"versus": "rule-threshold", "mean": -10.25, "ci95_low": -14.5,
                          "ci95_high": -6.0, "n": 3, "per_seed": [-10.0, -11.0, -9.75]},
}


def build_models(root: Path) -> Path:
    """``fixed`` (the plan above, DEFAULT, with an evaluation), ``idle`` (never acts, not
    evaluated) and ``lagging`` (never acts, evaluated below the rule)."""
    root.mkdir(parents=True, exist_ok=True)
    save_checkpoint(
        fixed_plan_model(FIXED_TARGETS),
        root / "fixed",
        **manifest_fields("fixed"),
        evaluation=EVALUATION,
    )
    save_checkpoint(fixed_plan_model({}), root / "idle", **manifest_fields("idle"))
    save_checkpoint(
        fixed_plan_model({}),
        root / "lagging",
        **manifest_fields("lagging"),
        evaluation=EVALUATION_BELOW_RULE,
    )
    (root / "DEFAULT").write_text("fixed\n", encoding="utf-8")
    return root


# The 12.3 m head of sites/12.3m-40k.yaml: 62 cutters on 0.1 m tracks.
BIG_HEAD = SiteConfig(cutterhead_diameter=12.3, cutter_life=40000)


def build_fleet_models(root: Path) -> Path:
    """``fixed`` (41 cutters, DEFAULT) and ``head-62`` (the 12.3 m head; replaces cutter 61)."""
    build_models(root)
    n = BIG_HEAD.n_cutters
    save_checkpoint(
        fixed_plan_model({n - 1: n - 1}, n), root / "head-62", **manifest_fields("head-62",
                                                                                 BIG_HEAD)
    )
    return root


@contextmanager
def serve(
    models_dir: Path, database_url: str, api_key: str | None = None, **settings: str
) -> Iterator[str]:
    """uvicorn serving app.main:app on a free loopback port; yields its base URL. ``settings``:
    more TBM_* variables by lower-case name (``fleet="..."`` is TBM_FLEET)."""
    port = free_port()
    env = {
        **os.environ,
        "TBM_MODELS_DIR": str(models_dir),
        "TBM_DATABASE_URL": database_url,
        "TBM_LOG_LEVEL": "WARNING",
        **{f"TBM_{name.upper()}": value for name, value in settings.items()},
    }
    env.pop("TBM_ACTIVE_MODEL", None)
    env.pop("TBM_API_KEY", None)
    if api_key is not None:
        env["TBM_API_KEY"] = api_key
    process = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1",
         "--port", str(port), "--log-level", "warning"],
        cwd=REPO,
        env=env,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"uvicorn exited with {process.returncode} before it was ready")
            try:
                with urllib.request.urlopen(f"{base}/readyz", timeout=2) as response:
                    if response.status == 200:
                        break
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("uvicorn was not ready within 60 s")
            time.sleep(0.2)
        yield base
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
