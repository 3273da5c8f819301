"""Minutes to a model above the rule, per site: ``python -m trainer train`` timed on each site.

    python -m bench.site_training [--site sites/6m.yaml ...] [--default-site] \
        [--out-models DIR] [--out bench/results/site_training.json] [--existing]

Each site is trained by the very command a site runs (``python -m trainer train --site FILE
--out DIR --model-id ID``, the default preset), in a process of its own, one after the other so
that no two runs share the 2 cores. From each run's manifest and learning curve the benchmark
reports:

- the wall time of each stage and of the whole run (the command's own wall time too);
- ``minutes_to_above_rule``: the run's wall time when the actor's validation first scored above
  the site's tuned rule on the validation seeds (None: never);
- the held-out paired difference against that rule (100 seeds unless ``--test-episodes``).

``--existing`` trains nothing and reports the models a run of this benchmark left in
``--out-models`` (wall time: the sum of their stages' times in the manifest).

No target is asserted here; docs/results.md quotes the file. The models stay in ``--out-models``
(``models/`` makes them the shipped ones; their manifests then name this very command line).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from tbmsim.config import SiteConfig, load_config

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SITES = (
    "sites/9.4m-250k.yaml", "sites/10m-300k.yaml", "sites/12.3m-40k.yaml",
)


def model_id_for(site: str | None) -> str:
    """``site-6m``, ``site-10m-300k``, ...; ``critic-plan-0`` for the default site."""
    return "critic-plan-0" if site is None else f"site-{Path(site).stem}"


def train_site(site: str | None, out: Path, test_episodes: int, existing: bool = False) -> dict:
    """Run the trainer on one site (``existing``: read the model a run made before instead)
    and report what its manifest and curve say."""
    model_id = model_id_for(site)
    command = [sys.executable, "-m", "trainer", "train", "--out", str(out), "--model-id",
               model_id, "--quiet"]
    if site is not None:
        command[4:4] = ["--site", site]
    if test_episodes != 100:
        command += ["--test-episodes", str(test_episodes)]
    wall = None
    if not existing:
        start = time.monotonic()
        subprocess.run(command, cwd=REPO, check=True)
        wall = time.monotonic() - start
    folder = out / model_id
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    kept = manifest["validation"]["kept_seed"]
    curve = json.loads(
        (folder / "stages" / "3-actor" / f"seed-{kept}" / "curve.json").read_text(encoding="utf-8")
    )
    above = next((row for row in curve if row["validation_minus_rule"] > 0), None)
    config = load_config(REPO / site) if site is not None else SiteConfig()
    evaluation = manifest["evaluation"]
    paired = evaluation["paired_difference"]
    stages = sum(manifest["stage_seconds"].values())
    return {
        "site": site or "default",
        "model_id": model_id,
        "n_cutters": config.n_cutters,
        "cutter_life": config.cutter_life,
        "cutterhead_diameter": config.cutterhead_diameter,
        # Read back (existing): the stages' sum, which leaves out the process's start.
        "wall_minutes": (stages if wall is None else wall) / 60.0,
        "timed_by": "the manifest's stage_seconds" if wall is None else "this benchmark",
        "command": manifest["command"],
        "stage_minutes": {k: v / 60.0 for k, v in manifest["stage_seconds"].items()},
        "minutes_to_above_rule": None if above is None else above["run_seconds"] / 60.0,
        "validation_minus_rule": curve[-1]["validation_minus_rule"],
        "held_out": {
            "episodes": evaluation["episodes"],
            "model_mean": evaluation["model"]["mean_reward"],
            "rule": paired["versus"],
            "minus_rule": {k: paired[k] for k in ("mean", "ci95_low", "ci95_high", "n")},
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--site", action="append", default=None,
                   help=f"site YAML (repeatable; default {', '.join(DEFAULT_SITES)})")
    p.add_argument("--default-site", action="store_true", help="also the default site")
    p.add_argument("--out-models", type=Path, default=Path("runs/site-training"))
    p.add_argument("--test-episodes", type=int, default=100)
    p.add_argument("--existing", action="store_true",
                   help="train nothing: report the models an earlier run left in --out-models")
    p.add_argument("--out", type=Path, default=Path("bench/results/site_training.json"))
    args = p.parse_args(argv)
    sites: list[str | None] = list(args.site or DEFAULT_SITES)
    if args.default_site:
        sites.insert(0, None)
    runs = [train_site(site, args.out_models, args.test_episodes, args.existing) for site in sites]
    result = {
        "benchmark": "site_training",
        "command": ["python", "-m", "bench.site_training", *(argv or sys.argv[1:])],
        "measured_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "load_average_at_end": list(os.getloadavg())},
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    for run in runs:
        paired = run["held_out"]["minus_rule"]
        above = run["minutes_to_above_rule"]
        print(f"{run['site']}: {run['n_cutters']} cutters, {run['wall_minutes']:.1f} min, above "
              f"the rule after {'never' if above is None else f'{above:.1f} min'}; held out "
              f"{paired['mean']:+.3f} [{paired['ci95_low']:+.3f}, {paired['ci95_high']:+.3f}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
