"""The ceiling (issue 19): the perfect-foresight planner, the best rule and the default model on
the same held-out episodes, and where the rule's reward goes that the planner keeps.

    python -m research.experiments.oracle_gap --episodes 20 \
        --out research/results/oracle_gap.json --doc docs/results.md

Single process, one episode after another (about a minute each for the planner on one core).
Each finished seed's row is appended at once to ``--rows`` (``oracle_gap.rows.jsonl`` beside
``--out``); ``--resume`` keeps the planner's rows of seeds already in ``--out`` or there (same
planner settings and rule) and plans only the others, so that a run cut short loses at most the
episode under way and a seed range can be extended. The rule and the model are replayed for a
kept row unless it was played with the same model (its manifest's SHA-256); the report lists
the kept rows planned by another command under ``reused``.
``--doc`` rewrites the section between ``<!-- begin oracle-gap -->`` and ``<!-- end oracle-gap
-->`` of that file (appended when absent) with the tables of this run.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE, EpisodeRecord, run_episode
from tbmsim.oracle import OracleSettings, plan_episode
from tbmsim.policies import best_rule
from trainer.results import write_doc_section

SECTION = "oracle-gap"
LOSS_KEYS = ("entries", "wear_only_entries", "delta", "span", "replacement", "movement",
             "broken", "replaced_cutters")


class PlanReplay:
    """A fixed list of per-stroke plans as a policy (the planner's plan, stroke by stroke)."""

    def __init__(self, plans, name: str = "oracle") -> None:
        self.plans = plans
        self.name = name
        self._stroke = 0

    def reset(self) -> None:
        self._stroke = 0

    def __call__(self, observation):
        plan = self.plans[self._stroke]
        self._stroke += 1
        return plan


def breakdown(record: EpisodeRecord, config: SiteConfig) -> dict[str, float]:
    """What one episode's plan cost, per term of the reward (docs/model.md section 6), and how
    many of its entries no blocky break of the stroke before forced ("wear-only")."""
    n = config.n_cutters
    w = config.cutter_weights
    c_w = float(w.sum())
    out = dict.fromkeys(LOSS_KEYS, 0.0)
    for stroke, info in enumerate(record.infos):
        out["broken"] += (n - info["good_cutters"]) / n
        acted = [*info["replaced"], *info["moved"]]
        if not acted:
            continue
        out["entries"] += 1
        forced = stroke > 0 and bool(record.infos[stroke - 1]["blocky_broken"])
        out["wear_only_entries"] += not forced
        out["delta"] += config.delta
        out["span"] += config.gamma * (max(acted) - min(acted) + 1) / n
        out["replacement"] += config.alpha * float(w[info["replaced"]].sum()) / c_w
        out["movement"] += config.beta * float(w[info["moved"]].sum()) / c_w
        out["replaced_cutters"] += len(info["replaced"])
    out["reward"] = record.total_reward
    out["lost"] = config.strokes_per_episode - record.total_reward
    return out


def paired(a: list[float], b: list[float]) -> dict[str, float]:
    from scipy import stats

    d = np.asarray(a) - np.asarray(b)
    half = float(stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)))
    return {"mean": float(d.mean()), "low": float(d.mean() - half),
            "high": float(d.mean() + half), "n": len(d)}


def _oracle_part(seed: int, config: SiteConfig, settings: OracleSettings,
                 env: CutterChangingEnv) -> dict:
    """The planner's side of one seed's row: its summary, passes and loss breakdown (the part
    that takes a minute or more)."""
    result = plan_episode(seed, config, settings)
    oracle_record = run_episode(PlanReplay(result.plans), env, seed, keep_infos=True)
    if abs(oracle_record.total_reward - result.reward) > 1e-9:
        raise RuntimeError(f"seed {seed}: the oracle's plan does not replay to its reward")
    return {**result.summary(), "passes": result.passes,
            "oracle": breakdown(oracle_record, config)}


def _baseline_part(row: dict, config: SiteConfig, env: CutterChangingEnv, rule, agent) -> dict:
    """The rule's and the model's side of a row, played now; the rule's reward must be the one
    the planner's search started from (else the environment changed since the planner ran)."""
    s = row["seed"]
    rule_record = run_episode(rule, env, s, keep_infos=True)
    if abs(rule_record.total_reward - row["best_rule_reward"]) > 1e-9:
        raise RuntimeError(
            f"seed {s}: the best rule now scores {rule_record.total_reward}, the planner's row "
            f"says {row['best_rule_reward']}: the environment changed, run without --resume"
        )
    started = time.perf_counter()
    model_record = run_episode(agent, env, s, keep_infos=True)
    return {
        "model_reward": model_record.total_reward,
        "model_seconds": round(time.perf_counter() - started, 2),
        "rule": breakdown(rule_record, config),
        "model": breakdown(model_record, config),
    }


def model_fingerprint(checkpoint) -> str:
    """SHA-256 of the checkpoint's manifest (which holds its weights' SHA-256): a model id can
    be retrained under the same name, so rows are matched to the model by this, not the id."""
    from tbmsim.checkpoint import sha256_of

    return sha256_of(Path(checkpoint.path) / "manifest.json")


def reusable_rows(out: Path, rows: Path, settings: OracleSettings, rule_name: str) -> dict:
    """Rows of earlier runs (``--resume``) by seed: those of the ``out`` report, then those of
    the ``rows`` JSONL file (later lines win), kept only where the planner ran with the same
    settings and the same best rule. Each value: ``{"row", "command", "model_fingerprint"}``."""
    found: dict[int, dict] = {}

    def offer(row: dict, meta: dict) -> None:
        if meta.get("settings") == settings.__dict__ and meta.get("best_rule") == rule_name:
            found[row["seed"]] = {"row": row, "command": meta.get("command"),
                                  "model_fingerprint": meta.get("model_fingerprint")}

    if out.is_file():
        report = json.loads(out.read_text(encoding="utf-8"))
        sources = {r["seed"]: r for r in report.get("reused", [])}
        for row in report["per_seed"]:
            # A row that an earlier resume reused keeps the command that planned it.
            origin = sources.get(row["seed"], {}).get("command", report.get("command"))
            offer(row, {**report, "command": origin})
    if rows.is_file():
        for line in rows.read_text(encoding="utf-8").splitlines():
            if line.strip():
                item = json.loads(line)
                offer(item["row"], item)
    return found


def run(episodes: int, seed: int, model: str, settings: OracleSettings, command: str = "",
        rows_path: Path | None = None, reuse: dict | None = None) -> dict:
    """Every seed of ``seed .. seed + episodes - 1``. A seed in ``reuse`` keeps its planner's
    part (the rule and the model replayed unless the row was played with this same model); each
    finished row is appended to ``rows_path`` at once, so that a run cut short loses at most
    the episode under way."""
    from trainer.__main__ import resolve_model
    from trainer.evaluate import CheckpointPolicy

    config = SiteConfig()
    env = CutterChangingEnv(config=config)
    rule = best_rule(config=config)
    checkpoint = resolve_model(model)
    agent = CheckpointPolicy(checkpoint)
    fingerprint = model_fingerprint(checkpoint)
    reuse = reuse or {}
    rows, reused = [], []
    for s in range(seed, seed + episodes):
        earlier = reuse.get(s)
        if earlier is None:
            row = _oracle_part(s, config, settings, env)
            row.update(_baseline_part(row, config, env, rule, agent))
        else:
            row = dict(earlier["row"])
            if earlier["model_fingerprint"] != fingerprint:
                row.update(_baseline_part(row, config, env, rule, agent))
            if earlier["command"] != command:
                reused.append({"seed": s, "command": earlier["command"]})
        rows.append(row)
        if rows_path is not None:
            line = {"command": earlier["command"] if earlier else command,
                    "settings": settings.__dict__, "best_rule": rule.name,
                    "model": checkpoint.model_id, "model_fingerprint": fingerprint, "row": row}
            with rows_path.open("a", encoding="utf-8") as f:
                f.write(json.dumps(line) + "\n")
        print(json.dumps({**{k: row[k] for k in ("seed", "reward", "best_rule_reward",
                                                  "model_reward", "gap", "seconds")},
                          "reused": earlier is not None}), flush=True)
    oracle = [r["reward"] for r in rows]
    ruled = [r["best_rule_reward"] for r in rows]
    modeled = [r["model_reward"] for r in rows]
    bounds = [r["upper_bound"] for r in rows]
    means = {
        who: {k: float(np.mean([r[who][k] for r in rows])) for k in (*LOSS_KEYS, "lost")}
        for who in ("oracle", "rule", "model")
    }
    return {
        "seeds": [seed, seed + episodes - 1],
        "best_rule": rule.name,
        "model": checkpoint.model_id,
        "model_fingerprint": fingerprint,
        "settings": settings.__dict__,
        "reused": reused,
        "mean": {"oracle": float(np.mean(oracle)), "best_rule": float(np.mean(ruled)),
                 "model": float(np.mean(modeled)), "upper_bound": float(np.mean(bounds))},
        "oracle_minus_rule": paired(oracle, ruled),
        "model_minus_rule": paired(modeled, ruled),
        "oracle_minus_model": paired(oracle, modeled),
        "bound_minus_oracle": {"mean": float(np.mean(np.subtract(bounds, oracle))),
                               "max": float(np.max(np.subtract(bounds, oracle)))},
        "seconds_per_episode": {"mean": float(np.mean([r["seconds"] for r in rows])),
                                "max": float(np.max([r["seconds"] for r in rows]))},
        "losses_per_episode": means,
        "per_seed": rows,
    }


def _ci(p: dict[str, float]) -> str:
    return f"{p['mean']:+.2f} [{p['low']:+.2f}, {p['high']:+.2f}]"


def _ranges(seeds: list[int]) -> str:
    """1, 2, 3, 7 -> "1..3, 7"."""
    out, start = [], None
    for a, b in zip(seeds, [*seeds[1:], None], strict=True):
        start = a if start is None else start
        if b != a + 1:
            out.append(f"{start}..{a}" if a != start else f"{a}")
            start = None
    return ", ".join(out)


def _reuse_sentence(report: dict) -> str:
    by_command: dict[str, list[int]] = {}
    for r in report.get("reused", []):
        by_command.setdefault(r["command"], []).append(r["seed"])
    return "".join(
        f" The planner's plans of seeds {_ranges(sorted(seeds))} are those of `{c}` (same "
        "planner settings and rule, kept by `--resume`; the rule and the model replayed with "
        "this run's model, the rule's rewards checked equal to the ones the planner started "
        "from)."
        for c, seeds in by_command.items()
    )


def _time_sentence(report: dict) -> str:
    """The planner's time on the episodes this run planned, where it kept others' rows: the
    kept ones were timed in another run, on a machine that may have been loaded otherwise."""
    kept = {r["seed"] for r in report.get("reused", [])}
    own = [r["seconds"] for r in report["per_seed"] if r["seed"] not in kept]
    if not kept or not own:
        return ""
    return (f" On the {len(own)} episodes this run planned: {np.mean(own):.0f} s on average, "
            f"at most {np.max(own):.0f} s.")


def markdown(report: dict, command: str) -> str:
    m = report["mean"]
    losses = report["losses_per_episode"]
    lines = [
        f"<!-- begin {SECTION} -->",
        "## The ceiling: the perfect-foresight planner (issue 19)",
        "",
        f"Written by `{command}`; per-seed numbers in "
        "[`research/results/oracle_gap.json`](../research/results/oracle_gap.json). Held-out "
        f"seeds {report['seeds'][0]}..{report['seeds'][1]}, default site. The planner "
        "(`python -m tbmsim oracle`, [`tbmsim/oracle.py`](../tbmsim/oracle.py)) reads each "
        "episode's whole future; its bound is an upper bound on every replacement-only plan of "
        "the episode." + _reuse_sentence(report),
        "",
        "| policy | mean reward | - best rule, per episode (95% CI) |",
        "|---|---|---|",
        f"| bound on any replacement-only plan | {m['upper_bound']:.2f} | "
        f"{m['upper_bound'] - m['best_rule']:+.2f} |",
        f"| perfect-foresight planner | {m['oracle']:.2f} | {_ci(report['oracle_minus_rule'])} |",
        f"| default model `{report['model']}` | {m['model']:.2f} | "
        f"{_ci(report['model_minus_rule'])} |",
        f"| best rule `{report['best_rule']}` | {m['best_rule']:.2f} | - |",
        "",
        f"Planner - default model: {_ci(report['oracle_minus_model'])}. Bound - planner "
        f"(the optimality gap): {report['bound_minus_oracle']['mean']:.3f} per episode on "
        f"average, at most {report['bound_minus_oracle']['max']:.3f}. Planner time: "
        f"{report['seconds_per_episode']['mean']:.0f} s per episode on average, at most "
        f"{report['seconds_per_episode']['max']:.0f} s (one process)." + _time_sentence(report),
        "",
        "Where the reward goes, per episode (the reward is 1000 less these; `broken` is the "
        "cutter-strokes spent at 0, divided by n):",
        "",
        "| per episode | planner | best rule | default model | rule - planner |",
        "|---|---|---|---|---|",
    ]
    names = {
        "lost": "reward lost (1000 - reward)",
        "entries": "entries",
        "wear_only_entries": "entries no blocky break forced",
        "replaced_cutters": "cutters replaced",
        "delta": "entry cost (delta each)",
        "span": "span cost (gamma (d_c + 1) / n)",
        "replacement": "replacement cost (alpha w / C_w)",
        "movement": "movement cost",
        "broken": "cutters at 0 (strokes / n)",
    }
    for key, label in names.items():
        o, r, d = losses["oracle"][key], losses["rule"][key], losses["model"][key]
        fmt = "{:.1f}" if key in ("entries", "wear_only_entries", "replaced_cutters") else "{:.3f}"
        lines.append(
            f"| {label} | {fmt.format(o)} | {fmt.format(r)} | {fmt.format(d)} | "
            f"{fmt.format(r - o)} |"
        )
    lines.append(f"<!-- end {SECTION} -->")
    return "\n".join(lines) + "\n"


def write_section(path: Path, text: str) -> None:
    """Replace this report's marked section of ``path`` (or append it)."""
    write_doc_section(path, text, SECTION)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=TEST_SEED_BASE)
    parser.add_argument("--model", default="critic-plan-0", help="checkpoint folder or model id")
    parser.add_argument("--window", type=int, default=OracleSettings.window)
    parser.add_argument("--bound-iterations", type=int, default=OracleSettings.bound_iterations)
    parser.add_argument("--out", type=Path, default=Path("research/results/oracle_gap.json"))
    parser.add_argument("--rows", type=Path, default=None,
                        help="JSONL file each finished seed's row is appended to (default: "
                        "--out with the suffix .rows.jsonl)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the planner's rows of seeds already in --out or --rows "
                        "(same settings and rule); plan only the others")
    parser.add_argument("--doc", type=Path, default=None, help="markdown file to update")
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error("--episodes: at least 2 for a paired interval")
    command = "python -m research.experiments.oracle_gap " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    settings = OracleSettings(window=args.window, bound_iterations=args.bound_iterations)
    rows_path = args.rows or args.out.with_suffix(".rows.jsonl")
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    reuse = (reusable_rows(args.out, rows_path, settings, best_rule(config=SiteConfig()).name)
             if args.resume else {})
    if not args.resume:
        # A fresh run: rows of an earlier one must not be mixed into a later resume of this.
        rows_path.write_text("", encoding="utf-8")
    report = {"command": command, **run(args.episodes, args.seed, args.model, settings,
                                        command, rows_path, reuse)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    text = markdown(report, command)
    if args.doc is not None:
        write_section(args.doc, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
