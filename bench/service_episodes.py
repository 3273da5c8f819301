"""Held-out episodes played through ``POST /recommend``: does the served model beat the service's
own rule for its site, stroke by stroke, as a TBM would ask it?

    python bench/service_episodes.py --models-dir DIR --model ID [--episodes 20] \
        [--out bench/results/service_episodes.json]

A uvicorn serves ``--models-dir`` on a scratch SQLite database. Each held-out episode
(``tbmsim.evaluation.TEST_SEED_BASE`` onwards, the model's own site) is played three times from
the same seed, every stroke asked of the service with the cutter lives, the cutters blocky rock
broke in the last stroke, a TBM id and the stroke number:

- ``model``: the model's plan (``replace`` and ``move`` of the answer) is carried out;
- ``rule``: the service's baseline plan (``baseline``, its rule for that site) is carried out;
- ``advised``: the plan ``recommended_source`` names is carried out.

It reports each one's mean episode reward, the paired differences model - rule and advised -
rule with their 95% intervals, how often the answer carried a value from a trained critic, and
the request latency. Every answer is checked to name the model asked for.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.serving import free_port, percentiles, stop, wait_ready  # noqa: E402
from tbmsim.actions import plan_from_json  # noqa: E402
from tbmsim.checkpoint import load_checkpoint  # noqa: E402
from tbmsim.env import CutterChangingEnv  # noqa: E402
from tbmsim.evaluation import TEST_SEED_BASE, paired_interval  # noqa: E402

WAYS = ("model", "rule", "advised")


def play(client: httpx.Client, model_id: str, config, seed: int, way: str, latency: list) -> dict:
    """One episode of ``seed`` carrying out the ``way`` plan of every answer."""
    env = CutterChangingEnv(config=config)
    life, _ = env.reset(seed=seed)
    broken: list[int] = []
    total, valued = 0.0, 0
    tbm_id = f"bench-{way}-{seed}"
    for stroke in range(config.strokes_per_episode):
        body = {"cutter_life": [float(v) for v in life], "blocky_broken": broken,
                "tbm_id": tbm_id, "stroke": stroke, "model": model_id}
        start = time.perf_counter()
        reply = client.post("/recommend", json=body)
        latency.append(time.perf_counter() - start)
        reply.raise_for_status()
        answer = reply.json()
        if answer["model"]["id"] != model_id:
            raise RuntimeError(f"asked {model_id}, answered by {answer['model']['id']}")
        if answer.get("values") is not None and answer["values"].get("model") is not None:
            valued += 1
        if way == "model" or (way == "advised" and answer["recommended_source"] == "model"):
            plan = plan_from_json(answer)
        else:
            plan = plan_from_json(answer["baseline"])
        life, reward, _, _, info = env.step_plan(plan)
        total += reward
        broken = [int(i) for i in info["blocky_broken"]]
    return {"reward": total, "valued_strokes": valued}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models-dir", type=Path, required=True)
    p.add_argument("--model", required=True, help="model id to ask for in every request")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=TEST_SEED_BASE)
    p.add_argument("--out", type=Path, default=Path("bench/results/service_episodes.json"))
    args = p.parse_args(argv)
    checkpoint = load_checkpoint(args.models_dir / args.model)
    config = checkpoint.site_config
    port = free_port()
    with tempfile.TemporaryDirectory() as scratch:
        env = {**os.environ, "TBM_MODELS_DIR": str(args.models_dir),
               "TBM_DATABASE_URL": f"sqlite:///{scratch}/bench.sqlite",
               "TBM_LOG_LEVEL": "WARNING"}
        server = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1",
             "--port", str(port)], env=env, cwd=Path(__file__).resolve().parents[1],
        )
        try:
            wait_ready(port, server)
            latency: list[float] = []
            episodes = {way: [] for way in WAYS}
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
                for seed in range(args.seed, args.seed + args.episodes):
                    for way in WAYS:
                        episodes[way].append(play(client, args.model, config, seed, way, latency))
        finally:
            stop(server)
    rewards = {way: np.array([e["reward"] for e in episodes[way]]) for way in WAYS}
    result = {
        "benchmark": "service_episodes",
        "command": ["python", "bench/service_episodes.py", *(argv or sys.argv[1:])],
        "measured_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "model": args.model,
        "n_cutters": config.n_cutters,
        "seeds": [args.seed, args.episodes],
        "mean_reward": {way: float(r.mean()) for way, r in rewards.items()},
        "model_minus_rule": paired_interval(rewards["model"] - rewards["rule"]),
        "advised_minus_rule": paired_interval(rewards["advised"] - rewards["rule"]),
        "strokes_with_a_critic_value": sum(e["valued_strokes"] for e in episodes["model"]),
        "strokes": args.episodes * config.strokes_per_episode,
        "latency": percentiles(latency),
        "per_seed": {way: r.tolist() for way, r in rewards.items()},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    for key in ("model_minus_rule", "advised_minus_rule"):
        d = result[key]
        print(f"{key}: {d['mean']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}] per episode "
              f"over {d['n']} held-out episodes")
    print(f"mean rewards: {result['mean_reward']}; answers with a critic value: "
          f"{result['strokes_with_a_critic_value']} of {result['strokes']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
