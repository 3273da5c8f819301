"""The rollout planner of ``POST /recommend`` (``"planner": "rollout"``, issue 19, item 2):
paired held-out comparison and latency.

    python bench/planner.py compare [--episodes 100] [--seeds test|validation] [--workers 2]
        [--futures K] [--horizon H] [--margin-se M] [--terminal-price P] [--seed S]
        [--model critic-plan-0] [--out bench/results/planner_compare.json] [--doc docs/results.md]
    python bench/planner.py latency [--states 300] [--rounds 3]
        [--out bench/results/planner_latency.json]
    python bench/planner.py table 'bench/results/planner_validation_*.json' [--doc docs/results.md]
    python bench/planner.py models [MODEL ...] [--doc docs/results.md]
    python bench/planner.py families [--doc docs/results.md]
    python bench/planner.py distilled MODEL [MODEL ...]
        [--compare bench/results/planner_compare_ground.json] [--agreement-episodes N]
        [--out bench/results/planner_distilled.json] [--doc docs/results.md]

``compare`` plays, on the same seeds (``tbmsim.evaluation.TEST_SEED_BASE`` by default), the
model's site's best rule, the model alone and the planner policy the service answers with
(the planner's plan where a cutter is at 0, the model's elsewhere:
``tbmsim.planner.PlannerPolicy``), with ``--workers`` processes over the seeds; it writes every
per-seed reward, the paired differences with 95% t intervals and the planner's time per
decision, and with ``--doc`` rewrites the section between ``<!-- begin planner -->`` and
``<!-- end planner -->``.

``latency`` starts ``uvicorn app.main:app`` on loopback (one worker, the shipped models, a fresh
SQLite database on ``/dev/shm`` so that no fsync is timed) and sends, from one keep-alive
connection, states taken from rule episodes on validation seeds: entry states with
``"planner": "rollout"``, and states with no cutter at 0 each sent without and right after with
the option, ``--rounds`` times. Beside it, in this process, the planner's ``decide`` on
the same entry states. The service's planner has the defaults of ``tbmsim.planner``. Targets
(issue 19): p99 at most 1 s at an entry state, p50 at most 2 ms where no cutter is at 0. Nothing
is asserted.

``table`` writes the settings tried with ``compare --seeds validation`` as one markdown table.

``families`` pairs the planner with candidate families scaled with the site's rule against
the fixed ones, on validation runs and on the models' held-out evaluations.

``models`` tabulates the planner with each model from the model folders'
``planner_evaluation.json`` (``python -m trainer evaluate-planner MODEL --write``), and with
``--doc`` rewrites the section between ``<!-- begin planner-models -->`` and ``<!-- end
planner-models -->``.

``distilled`` pairs models taught by the planner (``python -m trainer train --set
teacher=planner``) with a held-out ``compare`` run, seed by seed, without playing an episode
again: the model's manifest holds its reward minus the best rule's on each held-out seed, the
compare run every policy's reward on the same seeds. It checks that the two agree where they
overlap (the same seeds and rule, and the compare run's model minus rule equal to that model's
own manifest to 1e-6), then reports each new model against the rule, the compare run's model and
the planner, and how much of the planner's gain over that model it keeps. With ``--doc`` it
rewrites the section between ``<!-- begin planner-distil -->`` and ``<!-- end planner-distil -->``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from serving import percentiles, post_bytes, read_response, start_service, stop  # noqa: E402

from tbmsim.actions import decode  # noqa: E402
from tbmsim.checkpoint import Checkpoint, load_checkpoint  # noqa: E402
from tbmsim.env import CutterChangingEnv  # noqa: E402
from tbmsim.evaluation import (  # noqa: E402
    TEST_SEED_BASE,
    VALIDATION_SEED_BASE,
    paired_interval,
)
from tbmsim.planner import (  # noqa: E402
    DEFAULT_CRITIC_ENTRIES,
    DEFAULT_FUTURES,
    DEFAULT_GROUND,
    DEFAULT_HORIZON,
    DEFAULT_MARGIN_SE,
    DEFAULT_NARROW_SPAN,
    DEFAULT_TERMINAL_PRICE,
    RolloutPlanner,
)
from trainer.planner_evaluation import build_planner, planner_rule, play_seeds  # noqa: E402

SECTION = "planner"
SEED_BASES = {"test": TEST_SEED_BASE, "validation": VALIDATION_SEED_BASE}


def _model_folder(model: str) -> Path:
    folder = Path(model)
    if not folder.is_dir():
        folder = ROOT / "models" / model
    return folder


def _ci(p: dict) -> str:
    return f"{p['mean']:+.3f} [{p['low']:+.3f}, {p['high']:+.3f}]"


def compare(args: argparse.Namespace, command: str) -> dict:
    settings = {
        "futures": args.futures,
        "horizon": args.horizon,
        "seed": args.seed,
        "terminal_price": args.terminal_price,
        "margin_se": args.margin_se,
    }
    settings["ground"] = bool(args.ground)
    if args.critic_entries:
        settings["critic_entries"] = args.critic_entries
    if args.end_horizon is not None:
        settings["end_horizon"] = args.end_horizon
    if args.end_continuation:
        settings["end_continuation"] = True
    if args.narrow_span is not None:
        settings["narrow_span"] = args.narrow_span
    for key in ("horizons", "span_horizons", "life_levels", "fills"):
        value = getattr(args, key)
        if value is not None:
            settings[key] = value
    base = SEED_BASES[args.seeds]
    seeds = list(range(base + args.offset, base + args.offset + args.episodes))
    checkpoint = load_checkpoint(_model_folder(args.model))
    rule = planner_rule(checkpoint)
    planner = build_planner(checkpoint, settings)
    start = time.perf_counter()

    def progress(row: dict) -> None:
        print(
            f"seed {row['seed']}: rule {row['rule']['reward']:.3f} model "
            f"{row['model']['reward']:.3f} planner {row['planner']['reward']:.3f} "
            f"({row['planner']['episode_seconds']:.1f} s)",
            flush=True,
        )

    rows = play_seeds(
        _model_folder(args.model), seeds, settings, args.workers, args.offer_model,
        progress, drive_end=args.drive_end,
    )
    wall = time.perf_counter() - start
    reward = {k: np.array([r[k]["reward"] for r in rows]) for k in ("rule", "model", "planner")}
    decision_s = np.concatenate([r["planner"]["decision_seconds"] for r in rows])
    for r in rows:
        del r["planner"]["decision_seconds"]

    def mean_of(kind: str, key: str) -> float:
        return float(np.mean([r[kind][key] for r in rows]))

    return {
        "command": command,
        "created_at": datetime.now(UTC).replace(microsecond=0).isoformat(),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "model": checkpoint.model_id,
        "best_rule": rule.name,
        "seeds": [seeds[0], seeds[-1]],
        "seed_range": args.seeds,
        "episodes": len(seeds),
        "planner": {**planner.describe(), "offer_model": bool(args.offer_model),
                    "drive_end": bool(args.drive_end), "end_horizon": planner.end_horizon,
                    "end_continuation": planner.end_continuation},
        "workers": args.workers,
        "wall_seconds": wall,
        "mean": {k: float(v.mean()) for k, v in reward.items()},
        "planner_minus_rule": paired_interval(reward["planner"] - reward["rule"]),
        "planner_minus_model": paired_interval(reward["planner"] - reward["model"]),
        "model_minus_rule": paired_interval(reward["model"] - reward["rule"]),
        "entries_per_episode": {k: mean_of(k, "entries") for k in reward},
        "replaced_per_episode": {k: mean_of(k, "replaced") for k in reward},
        "bearing_failures_per_episode": {k: mean_of(k, "bearing_failures") for k in reward},
        "decisions": int(sum(r["planner"]["decisions"] for r in rows)),
        "overruled": int(sum(r["planner"]["overruled"] for r in rows)),
        "decision_seconds": {
            "p50": float(np.percentile(decision_s, 50)),
            "p99": float(np.percentile(decision_s, 99)),
            "max": float(decision_s.max()),
            "mean": float(decision_s.mean()),
        },
        "per_seed": rows,
    }


def markdown(report: dict, latency: dict | None) -> str:
    p = report["planner"]
    m = report["mean"]
    lines = [
        f"<!-- begin {SECTION} -->",
        "## An advisor that plans: the rollout planner (issue 19)",
        "",
        f"Written by `{report['command']}`; per-seed numbers in "
        "[`bench/results/planner_compare.json`](../bench/results/planner_compare.json). "
        f"{report['seed_range'].capitalize()} seeds {report['seeds'][0]}..{report['seeds'][1]} "
        f"({report['episodes']} episodes), default site, paired per seed. The planner "
        "([`tbmsim/planner.py`](../tbmsim/planner.py)) is what `POST /recommend` answers with "
        '`"planner": "rollout"` (docs/service.md): at a state with a cutter at 0 it scores the '
        "entry's candidate plans (the rule's own, renew the cutters at 0 alone, with those "
        f"failing within {', '.join(f'{h:g}' for h in p['horizons'])} strokes at mean wear, "
        f"with those failing within {', '.join(f'{h:g}' for h in p['span_horizons'])} inside "
        f"the entry's span, with those below life {', '.join(f'{v:g}' for v in p['life_levels'])}"
        f") by the return of \"candidate now, then the rule\" on K = {p['futures']} sampled "
        f"futures of H = {p['horizon']} strokes (seed {p['seed']}, terminal price "
        f"{p['terminal_price']:g}; a candidate overrules the rule's plan only when its mean "
        f"advantage exceeds {p['margin_se']:g} standard errors); elsewhere the model answers.",
        "",
        "| policy | mean reward | entries / episode | cutters replaced / episode |",
        "|---|---|---|---|",
    ]
    names = {
        "planner": f"rollout planner (K={p['futures']}, H={p['horizon']}), "
        f"`{report['model']}` elsewhere",
        "model": f"default model `{report['model']}`",
        "rule": f"best rule `{report['best_rule']}`",
    }
    for key, label in names.items():
        lines.append(
            f"| {label} | {m[key]:.2f} | {report['entries_per_episode'][key]:.1f} | "
            f"{report['replaced_per_episode'][key]:.1f} |"
        )
    d = report["decision_seconds"]
    lines += [
        "",
        "| paired, per episode | mean [95% CI] |",
        "|---|---|",
        f"| planner - best rule | {_ci(report['planner_minus_rule'])} |",
        f"| planner - default model | {_ci(report['planner_minus_model'])} |",
        f"| default model - best rule | {_ci(report['model_minus_rule'])} |",
        "",
        f"The planner decided {report['decisions']} entries and overruled the rule's plan at "
        f"{report['overruled']}. Its time per decision inside the evaluation: p50 "
        f"{d['p50'] * 1e3:.0f} ms, p99 {d['p99'] * 1e3:.0f} ms ({report['workers']} worker "
        f"processes on the {report['machine']['cpus']} shared cores; the whole run "
        f"{report['wall_seconds'] / 60:.1f} min).",
    ]
    if latency is not None:
        e = latency["service"]["entry_planner"]
        a = latency["service"]["no_entry_plain"]
        b = latency["service"]["no_entry_planner"]
        entry_met = "met" if e["p99_ms"] <= 1000.0 else "**missed**"
        if b["p50_ms"] <= 2.0:
            normal = "met"
        elif a["p50_ms"] > 2.0:
            normal = "**missed** on this machine at this load, by the normal path itself"
        else:
            normal = "**missed**, by the option"
        lines += [
            "",
            f"Latency (`{latency['command']}`, "
            "[`bench/results/planner_latency.json`](../bench/results/planner_latency.json), "
            f"{latency['created_at']}): `POST /recommend` through uvicorn, stored, at an entry "
            f"state with the planner p50 {e['p50_ms']:.1f} ms, p99 {e['p99_ms']:.1f} ms "
            f"(target: p99 at most 1 s, {entry_met}); where no cutter is at 0 p50 "
            f"{b['p50_ms']:.2f} ms with the option and {a['p50_ms']:.2f} ms without it, each "
            f"state sent both ways one after the other (target: at most 2 ms, {normal}); the "
            "advisor's part in process, p50 "
            f"{latency['advisor_no_entry']['with_planner']['p50_ms']:.3f} ms with the option's "
            f"steps against {latency['advisor_no_entry']['plain']['p50_ms']:.3f} ms without. "
            f"Load average {latency['machine']['load_average'][0]:.1f} on the "
            f"{latency['machine']['cpus']} cores at the end of that run.",
        ]
    lines.append(f"<!-- end {SECTION} -->")
    return "\n".join(lines) + "\n"


def validation_table(paths: list[Path], command: str) -> str:
    """The settings tried on validation seeds (``compare --seeds validation``), one row each."""
    reports = []
    for path in paths:
        report = json.loads(path.read_text(encoding="utf-8"))
        report["_file"] = path.name
        reports.append(report)
    reports.sort(
        key=lambda r: (
            r["planner"]["horizon"],
            r["planner"]["terminal_price"],
            r["planner"]["margin_se"],
            r["planner"]["futures"],
        )
    )
    lines = [
        f"<!-- begin {SECTION}-validation -->",
        "### Choosing the planner's settings on validation seeds",
        "",
        f"Written by `{command}`; each row is one `python bench/planner.py compare --seeds "
        "validation ...` run (its command in its JSON), on the same validation seeds, paired "
        "per seed; the test seeds above were run once, with the setting chosen here.",
        "",
        "| K futures | H strokes | terminal price | margin [se] | episodes | planner - best rule "
        "(95% CI) | planner - default model (95% CI) | overruled / decided | decision p50 / p99 "
        "[ms] | file |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        p = r["planner"]
        d = r["decision_seconds"]
        lines.append(
            f"| {p['futures']} | {p['horizon']} | {p['terminal_price']:g} | {p['margin_se']:g} "
            f"| {r['episodes']} | {_ci(r['planner_minus_rule'])} | "
            f"{_ci(r['planner_minus_model'])} | {r['overruled']} / {r['decisions']} | "
            f"{d['p50'] * 1e3:.0f} / {d['p99'] * 1e3:.0f} | `{r['_file']}` |"
        )
    lines.append(f"<!-- end {SECTION}-validation -->")
    return "\n".join(lines) + "\n"


def write_section(path: Path, text: str, section: str = SECTION) -> None:
    """Replace this report's marked section of ``path`` (or append it)."""
    # Imported here: the trainer loads Stable-Baselines3, which the planner's workers need not.
    from trainer.results import write_doc_section

    write_doc_section(path, text, section)


def _rule_states(checkpoint: Checkpoint, count: int) -> tuple[list, list, list]:
    """Entry states, the state one stroke before each, and states with no cutter at 0, from
    rule episodes on validation seeds."""
    rule = planner_rule(checkpoint)
    env = CutterChangingEnv(config=checkpoint.site_config)
    entry, before, healthy = [], [], []
    seed = VALIDATION_SEED_BASE
    rng = np.random.default_rng(0)
    while len(entry) < count or len(healthy) < count:
        life, _ = env.reset(seed=seed)
        done = False
        previous = None
        while not done:
            state = [round(float(v), 6) for v in life]
            if min(state) <= 0.0:
                if len(entry) < count and previous is not None:
                    entry.append(state)
                    before.append(previous)
            elif len(healthy) < count and rng.random() < 0.05:
                healthy.append(state)
            previous = state
            life, _, terminated, truncated, _ = env.step_plan(rule(life))
            done = terminated or truncated
        seed += 1
    return entry, before, healthy


def _advisor_path(checkpoint: Checkpoint, states: list, rounds: int) -> tuple[list, list]:
    """Where no cutter is at 0, in this process: the advisor alone against the advisor and the
    planner option's own steps (``planner_for``, ``planned_advice``, ``report_of``), taking
    turns state by state."""
    from app.services.advisor import Advisor
    from app.services.planner import planned_advice, planner_for, report_of

    advisor = Advisor()
    lives = [np.asarray(state, dtype=np.float64) for state in states]
    plain, planned = [], []
    for _ in range(rounds + 1):
        first, second = [], []
        for life in lives:
            start = time.perf_counter()
            advisor.advise(checkpoint, life, [], None)
            first.append(time.perf_counter() - start)
            start = time.perf_counter()
            planner = planner_for(advisor, checkpoint)
            advice = advisor.advise(checkpoint, life, [], None)
            report_of(planned_advice(advisor, checkpoint, planner, advice, life, [], None)[1])
            second.append(time.perf_counter() - start)
        plain, planned = plain + first, planned + second
    # The first round warms caches and is left out.
    return plain[len(lives) :], planned[len(lives) :]


async def _sequential(port: int, bodies: list[dict]) -> list[float]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    times = []
    try:
        for body in bodies:
            raw = post_bytes(port, "/recommend", body)
            start = time.perf_counter()
            writer.write(raw)
            await writer.drain()
            status, payload = await read_response(reader)
            times.append(time.perf_counter() - start)
            if status != 200:
                raise RuntimeError(f"POST /recommend answered {status}: {payload[:300]!r}")
    finally:
        writer.close()
    return times


def latency(args: argparse.Namespace, command: str) -> dict:

    import torch

    torch.set_num_threads(1)  # as the service (TBM_TORCH_THREADS=1)
    checkpoint = load_checkpoint(_model_folder(args.model))
    entry, before, healthy = _rule_states(checkpoint, args.states)
    rule = planner_rule(checkpoint)
    planner = RolloutPlanner(rule, checkpoint.site_config)
    planner.decide(np.asarray(entry[0]))
    decide = []
    for state, previous in zip(entry, before, strict=True):
        start = time.perf_counter()
        planner.decide(np.asarray(state), previous=np.asarray(previous))
        decide.append(time.perf_counter() - start)
    advisor_plain, advisor_planner = _advisor_path(checkpoint, healthy, args.rounds)
    work = Path(tempfile.mkdtemp(prefix="planner-bench-", dir="/dev/shm"))
    port, server = start_service(
        _model_folder(args.model).parent, work / "bench.sqlite", checkpoint.model_id
    )
    kinds = {"entry_planner": [], "no_entry_plain": [], "no_entry_planner": []}
    stroke = 0
    try:
        def bodies(states: list, planner_on: bool) -> list[dict]:
            nonlocal stroke
            out = []
            for state in states:
                stroke += 1
                body = {"cutter_life": state, "tbm_id": "BENCH", "stroke": stroke}
                if planner_on:
                    body["planner"] = "rollout"
                out.append(body)
            return out

        # Warm-up (first requests pay imports and caches), not counted.
        asyncio.run(_sequential(port, bodies(healthy[:20], False) + bodies(entry[:5], True)))
        for _ in range(args.rounds):
            # Each state with and without the option, one right after the other, so that both
            # kinds meet the same moments of the shared cores.
            mixed = [b for state in healthy for b in bodies([state], False) + bodies([state], True)]
            times = asyncio.run(_sequential(port, mixed))
            kinds["no_entry_plain"] += times[0::2]
            kinds["no_entry_planner"] += times[1::2]
            # Each entry state right after the stroke before it (not timed, stored as the
            # TBM's previous stroke): the planner reads the ground from that stroke's wear.
            paired = [
                b
                for state, previous in zip(entry, before, strict=True)
                for b in bodies([previous], False) + bodies([state], True)
            ]
            kinds["entry_planner"] += asyncio.run(_sequential(port, paired))[1::2]
    finally:
        stop(server)
    return {
        "command": command,
        "created_at": datetime.now(UTC).replace(microsecond=0).isoformat(),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_average": list(os.getloadavg()),
        },
        "model": checkpoint.model_id,
        "planner": planner.describe(),
        "states": {"entry": len(entry), "no_entry": len(healthy), "rounds": args.rounds},
        "decide_in_process": percentiles(decide),
        "advisor_no_entry": {
            "plain": percentiles(advisor_plain),
            "with_planner": percentiles(advisor_planner),
        },
        "service": {kind: percentiles(times) for kind, times in kinds.items()},
        "targets": {"entry_p99_ms": 1000.0, "no_entry_p50_ms": 2.0},
    }


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def _fills(text: str) -> list[tuple[float, float]]:
    return [tuple(float(v) for v in pair.split(":")) for pair in text.split(",") if pair.strip()]


def _fraction(policy: np.ndarray, oracle: np.ndarray, rule: np.ndarray, resamples: int,
              seed: int) -> dict:
    """Fraction of the oracle's gap over the rule that a policy closes, paired per seed:
    sum(policy - rule) / sum(oracle - rule), with a 95% percentile bootstrap over the seeds
    (``resamples`` resamples from ``seed``) and, beside it, the delta method's interval."""
    gain, gap = policy - rule, oracle - rule
    n = len(gain)
    ratio = float(gain.mean() / gap.mean())
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n, size=(resamples, n))
    boot = gain[picks].mean(axis=1) / gap[picks].mean(axis=1)
    # Delta method: var(g/o) ~ (var g - 2 r cov(g, o) + r^2 var o) / (n o^2).
    cov = np.cov(gain, gap, ddof=1)
    var = (cov[0, 0] - 2 * ratio * cov[0, 1] + ratio**2 * cov[1, 1]) / (n * gap.mean() ** 2)
    half = 1.959964 * float(np.sqrt(max(var, 0.0)))
    return {
        "fraction": ratio,
        "bootstrap_low": float(np.percentile(boot, 2.5)),
        "bootstrap_high": float(np.percentile(boot, 97.5)),
        "delta_low": ratio - half,
        "delta_high": ratio + half,
        "gain_mean": float(gain.mean()),
        "gap_mean": float(gap.mean()),
        "n": n,
        "resamples": resamples,
        "bootstrap_seed": seed,
    }


def _shown(path: Path) -> str:
    """``path`` as the report names it: relative to the repository where it lies inside it."""
    return str(path.relative_to(ROOT)) if path.is_absolute() and path.is_relative_to(ROOT) \
        else str(path)


def gap_report(args: argparse.Namespace, command: str) -> dict:
    """The fraction of the oracle's gap each compare report's planner closes on the oracle's
    seeds (``research/results/oracle_gap.json``), the rule's rewards checked to agree."""
    oracle = json.loads(args.oracle.read_text(encoding="utf-8"))
    by_seed = {r["seed"]: r for r in oracle["per_seed"]}
    out = {
        "command": command,
        "created_at": datetime.now(UTC).replace(microsecond=0).isoformat(),
        "oracle_file": _shown(args.oracle),
        "oracle_seeds": [min(by_seed), max(by_seed)],
        "oracle_episodes": len(by_seed),
        "oracle_command": oracle["command"],
        # Seeds whose plans an earlier oracle run made (kept by its --resume), by command.
        "oracle_reused": oracle.get("reused", []),
        "policies": [],
    }
    # The oracle given the planner's span narrowing (research.experiments.oracle_narrow_check):
    # the yardstick for a planner that narrows, which does what the replacement-only oracle
    # could not.
    narrowed_by_seed = None
    if args.oracle_narrowed is not None:
        narrowed = json.loads(args.oracle_narrowed.read_text(encoding="utf-8"))
        narrowed_by_seed = {r["seed"]: r for r in narrowed["per_seed"]}
        for seed, row in by_seed.items():
            known = narrowed_by_seed.get(seed)
            if known is None:
                raise SystemExit(f"{args.oracle_narrowed}: has no row for the oracle's seed {seed}")
            if abs(known["oracle"] - row["reward"]) > 1e-6:
                raise SystemExit(
                    f"{args.oracle_narrowed}: seed {seed}'s oracle reward differs from "
                    f"{args.oracle}'s"
                )
        out["oracle_narrowed_file"] = _shown(args.oracle_narrowed)
        out["oracle_narrowed_command"] = narrowed["command"]
    # The same fraction on the oracle's first --first seeds as well: the measurement made before
    # the oracle was extended, recomputed from the same files.
    first = set(sorted(by_seed)[: args.first]) if 0 < args.first < len(by_seed) else None
    for path in args.compare:
        report = json.loads(path.read_text(encoding="utf-8"))
        rows = [r for r in report["per_seed"] if r["seed"] in by_seed]
        if len(rows) != len(by_seed):
            raise SystemExit(f"{path}: has {len(rows)} of the oracle's {len(by_seed)} seeds")
        rule = np.array([r["rule"]["reward"] for r in rows])
        rule_oracle = np.array([by_seed[r["seed"]]["best_rule_reward"] for r in rows])
        if np.max(np.abs(rule - rule_oracle)) > 1e-6:
            raise SystemExit(f"{path}: the rule's rewards differ from the oracle file's")
        oracle_reward = np.array([by_seed[r["seed"]]["reward"] for r in rows])
        entry = {
            "file": _shown(path),
            "compare_command": report["command"],
            "compare_created_at": report["created_at"],
            "planner": report["planner"],
            "model": report["model"],
            "best_rule": report["best_rule"],
            "episodes": report["episodes"],
            "seeds": report["seeds"],
            "planner_minus_rule": report["planner_minus_rule"],
            "planner_minus_model": report["planner_minus_model"],
            "model_minus_rule": report["model_minus_rule"],
            "decision_seconds": report["decision_seconds"],
            "oracle_seeds_planner_minus_rule": paired_interval(
                np.array([r["planner"]["reward"] for r in rows]) - rule
            ),
            "oracle_seeds_model_minus_rule": paired_interval(
                np.array([r["model"]["reward"] for r in rows]) - rule
            ),
        }
        keep = None if first is None else np.array([r["seed"] in first for r in rows])
        for kind in ("planner", "model"):
            policy = np.array([r[kind]["reward"] for r in rows])
            entry[f"{kind}_gap_fraction"] = _fraction(
                policy, oracle_reward, rule, args.resamples, args.bootstrap_seed
            )
            if keep is not None:
                entry[f"{kind}_gap_fraction_first"] = _fraction(
                    policy[keep], oracle_reward[keep], rule[keep], args.resamples,
                    args.bootstrap_seed,
                )
            if narrowed_by_seed is not None:
                ceiling = np.array([narrowed_by_seed[r["seed"]]["narrowed"] for r in rows])
                entry[f"{kind}_gap_fraction_narrowed"] = _fraction(
                    policy, ceiling, rule, args.resamples, args.bootstrap_seed
                )
        out["policies"].append(entry)
    if first is not None:
        out["first_seeds"] = [min(first), max(first)]
    return out


def _planner_label(p: dict) -> str:
    return (f"planner K={p['futures']}, H={p['horizon']}, terminal price "
            f"{p['terminal_price']:g}, margin {p['margin_se']:g} se, ground "
            f"{'on' if p.get('ground') else 'off'}{_continuation_words(p, ', ')}"
            f"{_drive_end_words(p, ', ')}{_narrow_words(p, ', ')}")


def _narrow_words(p: dict, before: str) -> str:
    """Whether the planner narrows its chosen plans' spans by inward moves ("" where not)."""
    return f"{before}spans narrowed by moves" if p.get("narrow_span") else ""


def _drive_end_words(p: dict, before: str) -> str:
    """Whether the planner was told the strokes left to each episode's end ("" where not), and
    within how many strokes of it the futures run to the end, where not the horizon."""
    if not p.get("drive_end"):
        return ""
    end = p.get("end_horizon", p["horizon"])
    within = "" if end == p["horizon"] else f", planned to the end within {end} strokes"
    rule = ", the rollouts' rule too" if p.get("end_continuation") else ""
    return f"{before}told the drive end (strokes_left){within}{rule}"


def _default_policy(policies: list[dict], narrow_span: bool = DEFAULT_NARROW_SPAN) -> dict:
    """The held-out row whose planner has ``tbmsim.planner``'s default settings (the one the
    service serves), with ``narrow_span`` as given; the last row where none has."""
    for e in policies:
        p = e["planner"]
        if (p["futures"], p["horizon"], p["terminal_price"], p["margin_se"],
                bool(p.get("ground")), int(p.get("critic_entries", 0))) == (
                DEFAULT_FUTURES, DEFAULT_HORIZON, DEFAULT_TERMINAL_PRICE, DEFAULT_MARGIN_SE,
                DEFAULT_GROUND, DEFAULT_CRITIC_ENTRIES) and bool(
                p.get("narrow_span")) == narrow_span and (
                p["horizons"], p["span_horizons"], p["life_levels"], p.get("fills", [])
        ) == ([25.0, 50.0, 100.0, 200.0], [100.0, 300.0], [0.5], []) and not p.get(
                "drive_end"):
            return e
    return policies[-1]


def _closes(e: dict) -> tuple[str, dict]:
    """What a held-out row closes, in words, and the fraction item 3 judges it by: of the gap
    to the oracle with moves where the planner moves cutters and that oracle was measured."""
    f = e["planner_gap_fraction"]
    replacement = f"{f['fraction']:.1%} [{f['bootstrap_low']:.1%}, {f['bootstrap_high']:.1%}]"
    fm = e.get("planner_gap_fraction_narrowed")
    if not e["planner"].get("narrow_span") or fm is None:
        return replacement, f
    return (
        f"{fm['fraction']:.1%} [{fm['bootstrap_low']:.1%}, {fm['bootstrap_high']:.1%}] of the "
        f"gap to the oracle with the same moves ({replacement} of the replacement-only "
        "oracle's)", fm,
    )


def _last_told(policies: list[dict], narrow: bool) -> dict | None:
    """The last held-out row told the drive end, with or without the span narrowing."""
    told = [e for e in policies if e["planner"].get("drive_end")
            and bool(e["planner"].get("narrow_span")) == narrow]
    return told[-1] if told else None


def _closed_words(e: dict) -> str:
    """What a held-out row closes and what that says of the goal, in words."""
    words, judged = _closes(e)
    return f"{words}: it {_quarter_verdict(judged)}"


def _verdicts(policies: list[dict], default: dict, seeds: int) -> str:
    """The default planner's row judged against the goal, then the same planner told the drive
    end, then (where the default narrows spans) the two without the narrowing."""
    words, judged = _closes(default)
    text = (f"The planner's default is the row \"{_planner_label(default['planner'])}\": on "
            f"these {seeds} seeds it closes {words}, so it {_quarter_verdict(judged)}.")
    narrow = bool(default["planner"].get("narrow_span"))
    told = _last_told(policies, narrow)
    if told:
        text += (" Told the strokes left to each episode's end as well (`strokes_left`, which a "
                 "site gives where it knows its drive's length; \"The end of the drive\" "
                 f"below), it closes {_closed_words(told)}.")
    before = _default_policy(policies, narrow_span=False) if narrow else default
    if before is not default:
        text += (" Without its spans narrowed by moves (\"Narrower spans by inward moves\" "
                 f"below) it closed {_closed_words(before)}")
        told = _last_told(policies, False)
        if told:
            text += f"; told the drive end, {_closed_words(told)}"
        text += "."
    return text


def _quarter_verdict(fraction: dict) -> str:
    """What a fraction of the oracle's gap and its bootstrap interval say of the goal."""
    if fraction["bootstrap_low"] >= 0.25:
        return "reaches a quarter, and its interval's lower end does too"
    if fraction["fraction"] >= 0.25:
        return "reaches a quarter on its mean, but its 95% interval still reaches below one"
    if fraction["bootstrap_high"] < 0.25:
        return "does not reach a quarter, and its 95% interval lies below one"
    return "does not reach a quarter on its mean, though its 95% interval reaches above one"


def _continuation_words(p: dict, before: str = "") -> str:
    """How a planner's rollouts continue after the candidate's stroke, where not with the plain
    rule alone ("" then)."""
    entries = int(p.get("critic_entries", 0))
    if not entries:
        return ""
    where = ("every entry" if entries >= p["horizon"] else "the next entry" if entries == 1
             else f"the first {entries} entries")
    return f"{before}the model's critic at {where}"


def gap_markdown(report: dict, validation: list[Path], latency: dict | None) -> str:
    lines = [
        f"<!-- begin {SECTION}-causal -->",
        "## A causal planner that reads the ground (issue 19, item 3)",
        "",
        f"Written by `{report['command']}` from the `compare` runs it names (their commands "
        "below) and the oracle's per-seed rewards "
        f"([`{report['oracle_file']}`](../{report['oracle_file']})); "
        "[`bench/results/planner_gap.json`](../bench/results/planner_gap.json). The fraction of "
        "the gap closed is sum(policy - rule) / sum(oracle - rule) over the oracle's "
        f"{report['oracle_episodes']} held-out seeds "
        f"{report['oracle_seeds'][0]}..{report['oracle_seeds'][1]} (`{report['oracle_command']}`)"
        ", paired per seed; its 95% interval is a percentile bootstrap over the seeds (the delta "
        "method's beside it). The goal: at least a quarter.",
    ]
    first = report.get("first_seeds")
    if first is not None:
        lines += [
            "",
            f"How many seeds, and why: the first measurement used the oracle's first "
            f"{first[1] - first[0] + 1} seeds ({first[0]}..{first[1]}, the column on the right), "
            "where the causal planner's interval reached below a quarter. Before any further "
            "oracle episode was run, the plan was declared: extend the oracle to the 60 held-out "
            "seeds 2000000..2000059 (the first 20 episodes' plans kept, not recomputed: "
            "`--resume`), recompute every row's fraction and interval on those 60, and report it "
            "whether above or below a quarter. The main column is that measurement.",
        ]
    first_header = "" if first is None else (
        f" | on the first seeds {first[0]}..{first[1]} (bootstrap 95% CI)")
    with_moves = "oracle_narrowed_file" in report
    if with_moves:
        lines += [
            "",
            "The column \"of the gap to the oracle with moves\" measures against a higher "
            "ceiling: the oracle's plans with the same span narrowing by inward moves that a "
            "planner with `narrow_span` uses, kept at each entry where it raises the replayed "
            f"episode's reward (`{report['oracle_narrowed_command']}`, "
            f"[`{report['oracle_narrowed_file']}`](../{report['oracle_narrowed_file']})). The "
            "replacement-only oracle cannot move a cutter, so a planner that moves cutters is "
            "judged against this one.",
        ]
    moves_header = (" | of the gap to the oracle with moves (bootstrap 95% CI)"
                    if with_moves else "")
    lines += [
        "",
        "| policy | held-out run | fraction of the gap closed (bootstrap 95% CI) | delta "
        f"method{moves_header} | policy - rule on these seeds | policy - best rule, all seeds | "
        f"policy - default model, all seeds | decision p50 / p99 [ms]{first_header} |",
        "|---|---|---|---|---|---|---|---|" + ("" if first is None else "---|")
        + ("---|" if with_moves else ""),
    ]

    def moves_cell(e: dict, kind: str) -> str:
        fm = e.get(f"{kind}_gap_fraction_narrowed")
        if not with_moves or fm is None:
            return ""
        return (f" | {fm['fraction']:.1%} [{fm['bootstrap_low']:.1%}, "
                f"{fm['bootstrap_high']:.1%}]")

    def first_cell(e: dict, kind: str) -> str:
        f1 = e.get(f"{kind}_gap_fraction_first")
        if f1 is None:
            return ""
        return f" | {f1['fraction']:.1%} [{f1['bootstrap_low']:.1%}, {f1['bootstrap_high']:.1%}]"

    for e in report["policies"]:
        f = e["planner_gap_fraction"]
        p = e["planner"]
        d = e["decision_seconds"]
        label = _planner_label(p)
        lines.append(
            f"| {label} | `{e['compare_command']}` ({e['episodes']} seeds "
            f"{e['seeds'][0]}..{e['seeds'][1]}) | **{f['fraction']:.1%}** "
            f"[{f['bootstrap_low']:.1%}, {f['bootstrap_high']:.1%}] | "
            f"[{f['delta_low']:.1%}, {f['delta_high']:.1%}]{moves_cell(e, 'planner')} | "
            f"{_ci(e['oracle_seeds_planner_minus_rule'])} | {_ci(e['planner_minus_rule'])} | "
            f"{_ci(e['planner_minus_model'])} | {d['p50'] * 1e3:.0f} / {d['p99'] * 1e3:.0f}"
            f"{first_cell(e, 'planner')} |"
        )
    e = report["policies"][-1]
    f = e["model_gap_fraction"]
    lines.append(
        f"| default model `{e['model']}` | the same run | **{f['fraction']:.1%}** "
        f"[{f['bootstrap_low']:.1%}, {f['bootstrap_high']:.1%}] | "
        f"[{f['delta_low']:.1%}, {f['delta_high']:.1%}]{moves_cell(e, 'model')} | "
        f"{_ci(e['oracle_seeds_model_minus_rule'])} | "
        f"{_ci(e['model_minus_rule'])} | - | -{first_cell(e, 'model')} |"
    )
    m = report["policies"][-1]["model_gap_fraction"]
    lines += [
        "",
        f"The default model `{report['policies'][-1]['model']}` alone closes {m['fraction']:.1%} "
        f"[{m['bootstrap_low']:.1%}, {m['bootstrap_high']:.1%}] of it; the oracle is "
        f"+{m['gap_mean']:.3f} per episode over the rule on these "
        f"{report['oracle_episodes']} seeds. Decision times are "
        "inside the evaluation (the worker processes each run's command names, at nice 19 on "
        "the 2 shared cores beside other work: their tail is the machine's load more than the "
        "planner's).",
    ]
    default = _default_policy(report["policies"])
    lines += ["", _verdicts(report["policies"], default, report["oracle_episodes"])
              + " What ground changes: the futures "
        "of the old planner started in unknown ground (fresh walks), which is what the oracle "
        "knows and the rule does not: where blocky breaks are likely (the 1-in-10 band of "
        "Table 1) and how fast cutters wear. The ground drifts by at most 5% of its range a "
        "stroke, so the stroke just bored tells most of it: its wear over each cutter's "
        "rolling distance gives its rotations, hence its penetration, and the futures' walks "
        "start in ground that gives that penetration (`tbmsim.rollout.last_rotations`, "
        "`ground_positions`: the UCS walk spread over the positions that can give it, the "
        "joint count solved for; blocky chance as the true ground's on nearly every stroke). "
        "It reads the past only (the life one stroke before, the service's stored previous "
        "stroke), never the episode's future.",
        "",
        "What else was tried. On validation seeds richer candidate sets (23 "
        "families, filled spans among them), a margin of 1 se, terminal price 3, H = 200, "
        "K = 1024 and the model's own plan as a candidate moved the gain by less than their "
        "noise (table below): the candidates and the estimates are not what limits it. A "
        "better continuation of the rollouts than the rule after the first stroke, the "
        "model's candidate critic at the first 8 entries (a better base policy: +0.10 over the "
        "rule alone on validation seeds), gained +0.027 [+0.006, +0.048] over the default on "
        "80 validation seeds and nothing on the held-out ones (its row above; the section "
        "\"A better rollout continuation\" below). Left: the one-stroke reading of the ground "
        "(the UCS stays uncertain; the service stores one previous stroke), and "
        "continuations that plan rather than follow a fixed policy. What did move it: the "
        "end of the drive, which the planner had ignored (\"The end of the drive\" below), "
        "and, most, moves: every plan before, the oracle's too, only replaced cutters, and a "
        "move, counted at its source, narrows an entry's span (\"Narrower spans by inward "
        "moves\" below). "
        "Distilling the planner "
        "into the TD3 actor: the section \"Distilling the planner into the TD3 actor\" below.",
    ]
    if latency is not None:
        e = latency["service"]["entry_planner"]
        lines += [
            "",
            f"Through the service (`{latency['command']}`, "
            "[`bench/results/planner_latency.json`](../bench/results/planner_latency.json), "
            f"ground {'on' if latency['planner'].get('ground') else 'off'}, "
            f"{latency['created_at']}): an entry state with the planner p50 {e['p50_ms']:.1f} ms,"
            f" p99 {e['p99_ms']:.1f} ms (target p99 at most 1 s).",
        ]
    lines += [
        "",
        "### The settings tried on validation seeds",
        "",
        "Each row one `python bench/planner.py compare --seeds validation ...` run (its command "
        "in its JSON; runs made before `ground` became the default had it off, and their "
        "column says so), 40 validation seeds each, paired per seed with the row of the same "
        "seeds without ground and with the old defaults (`base`), and with the row of the "
        "same seeds with ground and the other defaults (`ground`, the planner's default since "
        "issue 19, item 3). Chosen first: the old defaults with ground on; the held-out seeds "
        "were run once, with it.",
        "",
        "| file | seeds | ground | candidates | K | H | terminal price | margin [se] | model's "
        "plan offered | rollout continuation | planner - best rule | - base (95% CI) | - ground "
        "(95% CI) | decision p99 [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    reports = [(path, json.loads(path.read_text(encoding="utf-8"))) for path in validation]
    # The validation rows the ground planner was chosen by came before its held-out run.
    held_out_at = _default_policy(report["policies"], narrow_span=False)["compare_created_at"]
    bases = {tuple(r["seeds"]): r for path, r in reports if path.stem.endswith("_base")}
    # The ground planner with the other settings at their defaults: the current default's row.
    grounds = {tuple(r["seeds"]): r for path, r in reports if path.stem.endswith("_ground")}

    def paired_with(r: dict, other: dict | None) -> str:
        if other is None or other is r:
            return "-"
        b = {x["seed"]: x["planner"]["reward"] for x in other["per_seed"]}
        return _ci(paired_interval(np.array(
            [x["planner"]["reward"] - b[x["seed"]] for x in r["per_seed"]])))

    for path, r in reports:
        p = r["planner"]
        versus = paired_with(r, bases.get(tuple(r["seeds"])))
        versus_ground = paired_with(r, grounds.get(tuple(r["seeds"])))
        rich = len(p["horizons"]) + len(p["span_horizons"]) + len(p["life_levels"]) + len(
            p.get("fills", []))
        late = " (run after the ground planner's held-out run: not used to choose ground)" if (
            r["created_at"] > held_out_at) else ""
        lines.append(
            f"| `{path.name}`{late} | {r['seeds'][0]}..{r['seeds'][1]} | "
            f"{'on' if p.get('ground') else 'off'} | {'rich' if rich > 7 else 'default'} "
            f"({rich} families) | {p['futures']} | {p['horizon']} | {p['terminal_price']:g} | "
            f"{p['margin_se']:g} | {'yes' if p.get('offer_model') else 'no'} | "
            f"{_continuation_words(p) or 'the rule'}"
            f"{_drive_end_words(p, '; ')}{_narrow_words(p, '; ')} | "
            f"{_ci(r['planner_minus_rule'])} | {versus} | {versus_ground} | "
            f"{r['decision_seconds']['p99'] * 1e3:.0f} |"
        )
    lines += [
        "",
        "`rich` candidates: horizons 10, 25, 50, 75, 100, 150, 200, 300; span horizons 50, 100,"
        " 200, 300, 500, 1000; life levels 0.3, 0.5, 0.7; and six filled spans (fails within h,"
        " then inside their span every cutter failing within f: 10:100, 10:300, 25:100, "
        "25:300, 50:300, 50:1000).",
        f"<!-- end {SECTION}-causal -->",
    ]
    return "\n".join(lines) + "\n"


def _taught(name: str, run: dict, rule: np.ndarray, model: np.ndarray,
            planner: np.ndarray) -> dict:
    """One planner-taught model against the compare run's policies, seed by seed."""
    student = load_checkpoint(_model_folder(name)).manifest
    evaluation = student.evaluation
    if evaluation is None or evaluation.paired_difference is None:
        raise SystemExit(f"{name}: its manifest has no held-out evaluation")
    paired = evaluation.paired_difference
    seeds = [x["seed"] for x in run["per_seed"]]
    if evaluation.seed != seeds[0] or paired.n != len(seeds) or seeds != list(
        range(seeds[0], seeds[0] + len(seeds))
    ):
        raise SystemExit(f"{name}: evaluated on {paired.n} seeds from {evaluation.seed}, "
                         f"the compare run on {len(seeds)} from {seeds[0]}")
    if paired.versus != run["best_rule"]:
        raise SystemExit(f"{name} is paired with {paired.versus}, the compare run with "
                         f"{run['best_rule']}")
    reward = rule + np.asarray(paired.per_seed)
    recipe = student.recipe or {}
    # The actor stage's own record: how many DAgger rounds ran (--max-minutes may cut them).
    kept = student.validation.kept_seed if student.validation is not None else 0
    actor_file = _model_folder(name) / "stages" / "3-actor" / f"seed-{kept}" / "summary.json"
    actor = json.loads(actor_file.read_text(encoding="utf-8")) if actor_file.is_file() else {}
    return {
        "dagger_rounds_done": actor["rounds"] - 1 if "rounds" in actor else None,
        "best_round": actor.get("best_round"),
        "model": student.model_id,
        "model_command": student.command,
        "teacher": recipe.get("teacher"),
        "recipe": student.recipe,
        "stage_seconds": student.stage_seconds,
        "critic_trained": student.critic_trained,
        "mean": float(reward.mean()),
        "model_minus_rule": paired_interval(reward - rule),
        "model_minus_compare_model": paired_interval(reward - model),
        "model_minus_planner": paired_interval(reward - planner),
        # Sums over the seeds, as the oracle's gap is: the share of the planner's gain over the
        # compare run's model (and over the rule) that the taught model has.
        "kept_of_gain_over_compare_model": float((reward - model).sum() / (planner - model).sum()),
        "kept_of_gain_over_rule": float((reward - rule).sum() / (planner - rule).sum()),
        "per_seed": [{"seed": s, "model": float(r)} for s, r in zip(seeds, reward, strict=True)],
    }


def distilled_report(args: argparse.Namespace, command: str) -> dict:
    """Planner-taught models paired with a stored compare run (see the module docstring)."""
    run = json.loads(args.compare.read_text(encoding="utf-8"))
    seeds = [x["seed"] for x in run["per_seed"]]
    rule = np.array([x["rule"]["reward"] for x in run["per_seed"]])
    model = np.array([x["model"]["reward"] for x in run["per_seed"]])
    planner = np.array([x["planner"]["reward"] for x in run["per_seed"]])
    # The rule's rewards of the compare run are those the trainer's evaluation paired with: the
    # compare run's model, evaluated by the trainer, must show the same differences.
    reference = load_checkpoint(_model_folder(run["model"])).manifest.evaluation.paired_difference
    if len(reference.per_seed) != len(seeds):
        raise SystemExit(f"{run['model']}: evaluated on {len(reference.per_seed)} seeds, the "
                         f"compare run on {len(seeds)}")
    mismatch = float(np.max(np.abs((model - rule) - np.asarray(reference.per_seed))))
    if reference.versus != run["best_rule"] or mismatch > 1e-6:
        raise SystemExit(f"{run['model']}'s manifest does not match the compare run "
                         f"(largest per-seed difference {mismatch:g})")
    compare = args.compare
    if compare.is_absolute() and compare.is_relative_to(ROOT):
        compare = compare.relative_to(ROOT)
    return {
        "command": command,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "compare": str(compare),
        "compare_command": run["command"],
        "compare_model": run["model"],
        "best_rule": run["best_rule"],
        "seeds": [seeds[0], seeds[-1]],
        "episodes": len(seeds),
        "planner": run["planner"],
        "mean": {"rule": float(rule.mean()), "compare_model": float(model.mean()),
                 "planner": float(planner.mean())},
        "planner_minus_compare_model": paired_interval(planner - model),
        "planner_minus_rule": paired_interval(planner - rule),
        "compare_model_minus_rule": paired_interval(model - rule),
        "compare_model_minus_planner": paired_interval(model - planner),
        "compare_model_kept_of_gain_over_rule": float(
            (model - rule).sum() / (planner - rule).sum()
        ),
        "models": [_taught(name, run, rule, model, planner) for name in args.models],
    }


def entry_agreement(models: list[str], futures: int, episodes: int) -> dict:
    """How often each model's plan, and its critic's, is the planner's at the entry states of
    ``episodes`` planner-driven validation episodes (the states a planner-taught actor is
    trained on, on seeds that gave no label): what the actor could copy of its teacher.
    The planner is the teacher of ``teacher: planner``: over the first model's tuned urgency
    rule, ``futures`` futures, the ground read from the stroke before."""
    checkpoints = [load_checkpoint(_model_folder(m)) for m in models]
    first = checkpoints[0]
    site, n = first.site_config, first.n_cutters
    planner = RolloutPlanner(first.feature_rule, site, futures=futures)
    env = CutterChangingEnv(config=site)
    entries = overruled = 0
    same = {c.model_id: {"model": 0, "critic": 0, "model_is_critic": 0} for c in checkpoints}
    for seed in range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + episodes):
        life, _ = env.reset(seed=seed)
        previous = None
        for _ in range(site.strokes_per_episode):
            decision = planner.decide(life, previous=previous)
            plan = first.feature_critic(life) if decision is None else decision.plan
            if decision is not None:
                entries += 1
                overruled += decision.overrules_rule
                for c in checkpoints:
                    own = decode(c.predict(c.observe(life)), n)
                    critic = c.feature_critic(life)
                    row = same[c.model_id]
                    row["model"] += own == plan
                    row["critic"] += critic == plan
                    row["model_is_critic"] += own == critic
            previous = life
            life, *_ = env.step_plan(plan)
    return {
        "episodes": episodes,
        "seeds": [VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + episodes - 1],
        "futures": futures,
        "entries": entries,
        "planner_overrules_rule": overruled,
        "share_equal_to_planner": {
            model_id: {k: v / max(1, entries) for k, v in row.items()}
            for model_id, row in same.items()
        },
    }


def _teacher_words(taught: dict) -> str:
    recipe = taught["recipe"] or {}
    if taught["teacher"] != "planner":
        return "the critic's policy"
    ground = "ground on" if recipe.get("planner_ground", True) else "ground off"
    return f"planner, K={recipe.get('planner_futures')}, {ground}"


def distilled_markdown(report: dict) -> str:
    base = report["compare_model"]
    lines = [
        f"<!-- begin {SECTION}-distil -->",
        "## Distilling the planner into the TD3 actor (issue 19, item 3)",
        "",
        f"Written by `{report['command']}`; [`bench/results/planner_distilled.json`]"
        "(../bench/results/planner_distilled.json). Each model is made by the command under "
        "the tables, `python -m trainer train --set teacher=planner` (docs/trainer.md, the site "
        "recipe): the recipe of `critic-plan-0` with the rollout planner as the actor's "
        "teacher at entry states (behaviour cloning and DAgger), its rules read from "
        "`critic-plan-0`'s (the same tuning; its candidate critic comes out identical). Paired "
        f"per seed with the compare run `{report['compare_command']}` on held-out seeds "
        f"{report['seeds'][0]}..{report['seeds'][1]} ({report['episodes']} episodes), from "
        "the per-seed rewards the models' manifests and that run hold.",
        "",
        "| policy | teacher | mean reward | - best rule (95% CI) | "
        f"- `{base}` (95% CI) | - planner (95% CI) | kept of the planner's gain over "
        f"`{base}` / over the rule |",
        "|---|---|---|---|---|---|---|",
        f"| rollout planner (ground on), `{base}` elsewhere | - | "
        f"{report['mean']['planner']:.2f} | {_ci(report['planner_minus_rule'])} | "
        f"{_ci(report['planner_minus_compare_model'])} | - | - |",
    ]
    for t in report["models"]:
        lines.append(
            f"| actor `{t['model']}` | {_teacher_words(t)} | {t['mean']:.2f} | "
            f"{_ci(t['model_minus_rule'])} | {_ci(t['model_minus_compare_model'])} | "
            f"{_ci(t['model_minus_planner'])} | {t['kept_of_gain_over_compare_model']:.0%} / "
            f"{t['kept_of_gain_over_rule']:.0%} |"
        )
    lines += [
        f"| default model `{base}` | the critic's policy | {report['mean']['compare_model']:.2f} "
        f"| {_ci(report['compare_model_minus_rule'])} | - | "
        f"{_ci(report['compare_model_minus_planner'])} | 0% / "
        f"{report['compare_model_kept_of_gain_over_rule']:.0%} |",
        f"| best rule `{report['best_rule']}` | - | {report['mean']['rule']:.2f} | - | - | - "
        "| - |",
        "",
        "Kept: sum over the seeds of (actor - `" + base + "`) over that of (planner - `" + base
        + "`), and the same over the rule.",
        "",
    ]
    for t in report["models"]:
        minutes = ", ".join(f"{k} {v / 60:.1f}" for k, v in (t["stage_seconds"] or {}).items())
        verdict = "beats" if t["model_minus_compare_model"]["low"] > 0 else "does not beat"
        lines.append(
            f"- `{t['model']}`: `{' '.join(t['model_command'])}` (minutes per stage: "
            f"{minutes}). Distillation: tried, the actor keeps "
            f"{t['kept_of_gain_over_compare_model']:.0%} of the planner's gain over `{base}`; "
            f"it {verdict} `{base}` with the paired 95% interval above 0. DAgger rounds run: "
            f"{t['dagger_rounds_done']} of {(t['recipe'] or {}).get('dagger_rounds')} (the "
            f"actor of round {t['best_round']} kept), "
            f"{(t['recipe'] or {}).get('grad_steps')} gradient steps a round."
        )
    agreement = report.get("agreement")
    if agreement:
        lines += [
            "",
            f"What the actors copy: at the {agreement['entries']} entry states of "
            f"{agreement['episodes']} episodes driven by the planner with ground (validation "
            f"seeds {agreement['seeds'][0]}..{agreement['seeds'][1]}: no label came from them, "
            "they only chose the best DAgger round; the planner overrules the rule at "
            f"{agreement['planner_overrules_rule']} of them), how often a plan equals the "
            "planner's:",
            "",
            "| model | its own plan | its critic's plan (observed) | own plan = critic's |",
            "|---|---|---|---|",
        ]
        lines += [
            f"| `{model_id}` | {row['model']:.1%} | {row['critic']:.1%} | "
            f"{row['model_is_critic']:.1%} |"
            for model_id, row in agreement["share_equal_to_planner"].items()
        ]
    lines.append(f"<!-- end {SECTION}-distil -->")
    return "\n".join(lines) + "\n"


def models_markdown(folders: list[Path], command: str) -> str:
    """The planner with every model that has a ``planner_evaluation.json``, one row each, read
    from the files (``python -m trainer evaluate-planner MODEL --write``)."""
    from tbmsim.checkpoint import read_planner_evaluation

    def interval(p) -> str:
        return f"{p.mean:+.3f} [{p.ci95_low:+.3f}, {p.ci95_high:+.3f}]"

    lines = [
        f"<!-- begin {SECTION}-models -->",
        "## The planner with every shipped model",
        "",
        f"Written by `{command}` from each model folder's `planner_evaluation.json`, which "
        "`python -m trainer evaluate-planner MODEL --episodes 100 --workers 2 --write` wrote "
        "(its command is in the file; docs/trainer.md). Each row: the service's planner "
        "(`\"planner\": \"rollout\"`, its default settings) with that model on its own site's "
        "held-out seeds, paired per seed with the model's best rule and with the model alone. "
        "The service reports the row's numbers with every planned answer for that model "
        "(`planner.held_out`) and advises the rule's plan at entries where the planner "
        "lost to the rule on average (docs/service.md, \"The planner\").",
        "",
        "| model | cutters | cutter life [m] | best rule | episodes | planner - best rule (95% CI) "
        "| planner - model (95% CI) | model - best rule (95% CI) | entries / episode (planner, "
        "rule) | overruled / decided | decision p50 / p99 [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for folder in folders:
        e = read_planner_evaluation(folder)
        if e is None:
            continue
        checkpoint = load_checkpoint(folder)
        site = checkpoint.site_config
        times = e.decision_seconds
        timing = "-" if times is None else f"{times.p50 * 1000:.0f} / {times.p99 * 1000:.0f}"
        lines.append(
            f"| `{e.model_id}` | {checkpoint.n_cutters} | {site.cutter_life:,.0f} | "
            f"`{e.best_rule}` | {e.episodes} | {interval(e.planner_minus_rule)} | "
            f"{interval(e.planner_minus_model)} | {interval(e.model_minus_rule)} | "
            f"{e.entries_per_episode['planner']:.1f}, {e.entries_per_episode['rule']:.1f} | "
            f"{e.overruled} / {e.decisions} | {timing} |"
        )
    lines.append(f"<!-- end {SECTION}-models -->")
    return "\n".join(lines) + "\n"


def families_markdown(validation: list[Path], held_out: list[Path], command: str) -> str:
    """The candidate families scaled with the site's rule against the fixed ones of the
    default site: validation ``compare`` runs (each file paired with its ``_scaled`` sibling)
    and held-out evaluations (each ``planner_evaluation_fixed_families_MODEL.json`` paired with
    that model folder's ``planner_evaluation.json``), per seed."""
    from tbmsim.checkpoint import PlannerEvaluation, read_planner_evaluation

    def families(p: dict) -> str:
        return f"{', '.join(f'{h:g}' for h in p['horizons'])}; span " + ", ".join(
            f"{h:g}" for h in p["span_horizons"])

    lines = [
        f"<!-- begin {SECTION}-families -->",
        "### Candidate families scaled with the site's rule",
        "",
        f"Written by `{command}`. The planner's candidate families renew the cutters failing "
        "within some strokes at mean wear, and those inside the entry's span failing within "
        "some more. They were chosen on the default site, whose rule looks 50 strokes ahead "
        "(25, 50, 100, 200; span 100, 300). Scaled with each site's own rule they are 0.5, 1, 2 "
        "and 4 times its horizon (span 2 and 6 times): the same numbers on the default site, "
        "families of a few strokes on a site whose rule looks 3 strokes ahead. Validation "
        "first (`python bench/planner.py compare --model MODEL --seeds validation ...`, the "
        "scaled run with `--horizons` and `--span-horizons` given), paired per seed:",
        "",
        "| model | seeds | fixed families | scaled families | fixed: planner - model | "
        "scaled: planner - model | scaled - fixed (95% CI) |",
        "|---|---|---|---|---|---|---|",
    ]
    for path in validation:
        fixed = json.loads(path.read_text(encoding="utf-8"))
        scaled = json.loads(path.with_name(path.stem + "_scaled.json").read_text("utf-8"))
        rewards = {r["seed"]: r["planner"]["reward"] for r in fixed["per_seed"]}
        gain = paired_interval(np.array(
            [r["planner"]["reward"] - rewards[r["seed"]] for r in scaled["per_seed"]]))
        lines.append(
            f"| `{fixed['model']}` | {fixed['seeds'][0]}..{fixed['seeds'][1]} | "
            f"{families(fixed['planner'])} | {families(scaled['planner'])} | "
            f"{_ci(fixed['planner_minus_model'])} | {_ci(scaled['planner_minus_model'])} | "
            f"{_ci(gain)} |"
        )
    lines += [
        "",
        "Held out (`python -m trainer evaluate-planner MODEL --episodes 100 --workers 2 "
        "--write`, before the change with the fixed families, kept as "
        "`bench/results/planner_evaluation_fixed_families_MODEL.json`, and after it), paired "
        "per seed:",
        "",
        "| model | seeds | fixed: planner - model | scaled: planner - model | scaled: planner - "
        "rule | scaled - fixed (95% CI) |",
        "|---|---|---|---|---|---|",
    ]

    def interval(pair) -> str:
        return f"{pair.mean:+.3f} [{pair.ci95_low:+.3f}, {pair.ci95_high:+.3f}]"

    for path in held_out:
        fixed = PlannerEvaluation.model_validate_json(path.read_text(encoding="utf-8"))
        scaled = read_planner_evaluation(_model_folder(fixed.model_id))
        if scaled is None or list(scaled.seeds) != list(fixed.seeds):
            raise SystemExit(f"{path}: no evaluation of {fixed.model_id} on the same seeds")
        if scaled.planner == fixed.planner:
            raise SystemExit(
                f"{path}: {fixed.model_id}'s planner_evaluation.json measured the same "
                "families; run python -m trainer evaluate-planner for it first"
            )
        gain = paired_interval(np.array(scaled.planner_minus_rule.per_seed)
                               - np.array(fixed.planner_minus_rule.per_seed))
        lines.append(
            f"| `{fixed.model_id}` | {fixed.seed}..{fixed.seed + fixed.episodes - 1} | "
            f"{interval(fixed.planner_minus_model)} | {interval(scaled.planner_minus_model)} | "
            f"{interval(scaled.planner_minus_rule)} | {_ci(gain)} |"
        )
    lines.append(f"<!-- end {SECTION}-families -->")
    return "\n".join(lines) + "\n"


def _write_report(path: Path, report: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")


def _quoted_latency(path: Path) -> dict | None:
    """The latency run a doc section quotes, when its file is there."""
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("compare", help="paired held-out comparison")
    c.add_argument("--episodes", type=int, default=100)
    c.add_argument("--seeds", choices=sorted(SEED_BASES), default="test")
    c.add_argument("--offset", type=int, default=0, help="skip this many seeds of the range")
    c.add_argument("--workers", type=int, default=2)
    c.add_argument("--futures", type=int, default=DEFAULT_FUTURES)
    c.add_argument("--horizon", type=int, default=DEFAULT_HORIZON)
    c.add_argument("--margin-se", type=float, default=DEFAULT_MARGIN_SE)
    c.add_argument("--terminal-price", type=float, default=DEFAULT_TERMINAL_PRICE)
    c.add_argument("--seed", type=int, default=0, help="the planner's seed")
    c.add_argument("--offer-model", action="store_true",
                   help="the model's own plan is one more candidate at entries")
    c.add_argument("--ground", action=argparse.BooleanOptionalAction, default=DEFAULT_GROUND,
                   help="futures start in the ground the last stroke's wear shows")
    c.add_argument("--critic-entries", type=int, default=DEFAULT_CRITIC_ENTRIES,
                   help="rollout entries after the first stroke decided by the model's "
                        "candidate critic instead of the rule (0: the rule's alone)")
    c.add_argument("--end-horizon", type=int, default=None,
                   help="with --drive-end: plan to the end a drive ending within this many "
                   "strokes (default: the horizon)")
    c.add_argument("--end-continuation", action="store_true",
                   help="with --drive-end: the rule continuing the rollouts looks no further "
                   "than the drive's end")
    c.add_argument("--drive-end", action="store_true",
                   help="tell the planner the strokes left to the episode's end (strokes_left)")
    c.add_argument("--narrow-span", action=argparse.BooleanOptionalAction, default=None,
                   help="narrow the chosen plan's span by inward moves (tbmsim.narrowing; "
                   "default: the planner's)")
    c.add_argument("--horizons", type=_floats, default=None, help="e.g. 25,50,100,200")
    c.add_argument("--span-horizons", type=_floats, default=None, help="e.g. 100,300")
    c.add_argument("--life-levels", type=_floats, default=None, help="e.g. 0.5")
    c.add_argument("--fills", type=_fills, default=None, help="h:f pairs, e.g. 25:300,50:300")
    c.add_argument("--model", default="critic-plan-0", help="model id under models/ or a folder")
    c.add_argument("--out", type=Path, default=ROOT / "bench/results/planner_compare.json")
    c.add_argument("--latency", type=Path, default=ROOT / "bench/results/planner_latency.json",
                   help="latency JSON quoted in --doc's section when it exists")
    c.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    lat = sub.add_parser("latency", help="latency of the planner option through uvicorn")
    lat.add_argument("--states", type=int, default=300)
    lat.add_argument("--rounds", type=int, default=3)
    lat.add_argument("--model", default="critic-plan-0")
    lat.add_argument("--out", type=Path, default=ROOT / "bench/results/planner_latency.json")
    lat.add_argument("--compare", type=Path,
                     default=ROOT / "bench/results/planner_compare.json",
                     help="the compare run whose section --doc writes again, quoting this run")
    lat.add_argument("--doc", type=Path, default=None,
                     help="markdown file whose planner section to write again")
    g = sub.add_parser("gap", help="fraction of the oracle's gap closed, from compare runs")
    g.add_argument("compare", type=Path, nargs="+", help="compare JSON files (held-out)")
    g.add_argument("--oracle", type=Path, default=ROOT / "research/results/oracle_gap.json")
    g.add_argument("--oracle-narrowed", type=Path, default=None,
                   help="the oracle given the planner's span narrowing "
                   "(research/results/oracle_narrow_check.json): a second fraction per row")
    g.add_argument("--validation", default="bench/results/planner_validation40*.json",
                   help="glob of the validation runs to tabulate")
    g.add_argument("--first", type=int, default=20,
                   help="also the fraction on the oracle's first N seeds (0: not)")
    g.add_argument("--resamples", type=int, default=10000)
    g.add_argument("--bootstrap-seed", type=int, default=0)
    g.add_argument("--out", type=Path, default=ROOT / "bench/results/planner_gap.json")
    g.add_argument("--latency", type=Path, default=ROOT / "bench/results/planner_latency.json")
    g.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    d = sub.add_parser("distilled", help="a planner-taught model paired with a compare run")
    d.add_argument("models", nargs="+", help="model ids under models/ or folders")
    d.add_argument("--compare", type=Path,
                   default=ROOT / "bench/results/planner_compare_ground.json",
                   help="held-out compare JSON of the planner and the default model")
    d.add_argument("--agreement-episodes", type=int, default=0,
                   help="planner-driven validation episodes whose entry states count how often "
                   "the model's plan is the planner's (0: none)")
    d.add_argument("--out", type=Path, default=ROOT / "bench/results/planner_distilled.json")
    d.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    ms = sub.add_parser("models", help="markdown table of the models' planner evaluations")
    ms.add_argument("models", nargs="*", help="model ids or folders (default: every one under "
                    "models/ with a planner_evaluation.json)")
    ms.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    fam = sub.add_parser("families", help="scaled candidate families against fixed ones")
    fam.add_argument("--validation", default="bench/results/planner_site_validation*.json",
                     help="glob of the fixed-family validation runs (each beside its _scaled)")
    fam.add_argument("--held-out",
                     default="bench/results/planner_evaluation_fixed_families_*.json",
                     help="glob of the fixed-family held-out evaluations")
    fam.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    table = sub.add_parser("table", help="markdown table of validation runs of compare")
    table.add_argument("files", type=Path, nargs="+", help="JSON files or quoted globs")
    table.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    args = parser.parse_args(argv)
    command = "python bench/planner.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    if args.command == "compare":
        if args.episodes < 2:
            parser.error("--episodes: at least 2 for a paired interval")
        report = compare(args, command)
        _write_report(args.out, report)
        quoted = _quoted_latency(args.latency)
        text = markdown(report, quoted)
        if args.doc is not None:
            write_section(args.doc, text)
        print(text)
    elif args.command == "gap":
        report = gap_report(args, command)
        _write_report(args.out, report)
        quoted = _quoted_latency(args.latency)
        text = gap_markdown(report, sorted(ROOT.glob(args.validation)), quoted)
        if args.doc is not None:
            write_section(args.doc, text, f"{SECTION}-causal")
        print(text)
    elif args.command == "distilled":
        report = distilled_report(args, command)
        if args.agreement_episodes > 0:
            # The served planner (ground on, the default K): the teacher of the main run.
            report["agreement"] = entry_agreement(
                [*args.models, report["compare_model"]], DEFAULT_FUTURES,
                args.agreement_episodes,
            )
        _write_report(args.out, report)
        text = distilled_markdown(report)
        if args.doc is not None:
            write_section(args.doc, text, f"{SECTION}-distil")
        print(text)
    elif args.command == "models":
        folders = (
            [_model_folder(m) for m in args.models]
            if args.models
            else sorted(f.parent for f in (ROOT / "models").glob("*/planner_evaluation.json"))
        )
        text = models_markdown(folders, command)
        if args.doc is not None:
            write_section(args.doc, text, f"{SECTION}-models")
        print(text)
    elif args.command == "families":
        validation = [
            path for path in sorted(ROOT.glob(args.validation))
            if not path.stem.endswith("_scaled")
        ]
        text = families_markdown(validation, sorted(ROOT.glob(args.held_out)), command)
        if args.doc is not None:
            write_section(args.doc, text, f"{SECTION}-families")
        print(text)
    elif args.command == "table":
        files = []
        for pattern in args.files:
            # A quoted glob is expanded here, so that the command written stays short.
            found = sorted(ROOT.glob(str(pattern))) if "*" in str(pattern) else [pattern]
            files.extend(found)
        text = validation_table(files, command)
        if args.doc is not None:
            write_section(args.doc, text, f"{SECTION}-validation")
        print(text)
    else:
        report = latency(args, command)
        _write_report(args.out, report)
        if args.doc is not None:
            # The section of the compare run it belongs to, that run's numbers unchanged.
            compared = json.loads(args.compare.read_text(encoding="utf-8"))
            write_section(args.doc, markdown(compared, report))
        print(json.dumps({k: v for k, v in report.items() if k != "command"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
