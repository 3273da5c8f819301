"""``python -m tbmsim``: evaluate and tune the rule-based policies, plot episodes, plan one
episode with perfect foresight (``oracle``), and run a simulated TBM against the service
(``stream``)."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

from tbmsim.cli_types import non_negative_int, positive_int
from tbmsim.config import ConfigError, SiteConfig, load_config
from tbmsim.evaluation import TEST_SEED_BASE, TRAIN_SEED_BASE, evaluate, run_episode
from tbmsim.geology import GeologyLogError
from tbmsim.policies import RULE_SETTINGS_PATH, best_rule, rule_policies

TABLE_COLUMNS = [
    ("policy", "{}"),
    ("mean reward", "{:.1f}"),
    ("std", "{:.1f}"),
    ("min", "{:.1f}"),
    ("replaced / stroke", "{:.3f}"),
    ("moved / stroke", "{:.3f}"),
    ("broken / stroke", "{:.3f}"),
    ("entries / episode", "{:.1f}"),
    ("bearing failures / episode", "{:.2f}"),
]


def markdown_table(rows: list[dict]) -> str:
    head = "| " + " | ".join(name for name, _ in TABLE_COLUMNS) + " |"
    rule = "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|"
    body = [
        "| " + " | ".join(fmt.format(row[name]) for name, fmt in TABLE_COLUMNS) + " |"
        for row in rows
    ]
    return "\n".join([head, rule, *body])


def _site(args: argparse.Namespace) -> SiteConfig:
    return load_config(args.site) if args.site else SiteConfig()


def cmd_evaluate_rules(args: argparse.Namespace) -> int:
    config = _site(args)
    results = [
        evaluate(p, config, args.episodes, args.seed, geology_log=args.geology_log)
        for p in rule_policies(args.settings, config)
    ]
    if args.json:
        print(json.dumps([r.model_dump() for r in results], indent=1))
    else:
        print(
            f"Rule-based policies on {args.episodes} held-out episodes "
            f"(seeds {args.seed}..{args.seed + args.episodes - 1}), "
            f"{config.strokes_per_episode} strokes each:\n"
        )
        print(markdown_table([r.table_row() for r in results]))
    return 0


def cmd_tune_rules(args: argparse.Namespace) -> int:
    from tbmsim.rules_tuning import tune_rules, write_rule_settings

    config = _site(args)
    best = tune_rules(config, args.episodes, args.seed, progress=not args.quiet)
    command = "python -m tbmsim " + shlex.join(sys.argv[1:])
    path = write_rule_settings(
        best, args.out, config=config, episodes=args.episodes, seed=args.seed, command=command
    )
    for kind, entry in best.items():
        print(f"{kind}: {entry['params']} -> {entry['train_mean_reward']:.2f}")
    print(f"wrote {path}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from tbmsim.env import CutterChangingEnv
    from tbmsim.plotting import plot_episode, plot_geology

    config = _site(args)
    env = CutterChangingEnv(config=config, geology_log=args.geology_log)
    policy = best_rule(args.settings, config)
    record = run_episode(policy, env, args.seed)
    out = Path(args.out)
    geology_png = plot_geology(env.geology, out / f"geology_seed{args.seed}.png")
    strokes = (args.first, args.last) if args.last else None
    episode_png = plot_episode(
        record,
        out / f"episode_seed{args.seed}.png",
        title=f"{policy.name}, seed {args.seed}: total reward {record.total_reward:.1f}",
        strokes=strokes,
    )
    print(geology_png)
    print(episode_png)
    return 0


def cmd_oracle(args: argparse.Namespace) -> int:
    from tbmsim.oracle import OracleSettings, plan_episode, plans_to_json

    out = Path(args.plan_out)
    if not out.parent.is_dir():
        raise ValueError(f"--plan-out: folder {out.parent} does not exist")
    config = _site(args)
    settings = OracleSettings(window=args.window, bound_iterations=args.bound_iterations)
    result = plan_episode(args.seed, config, settings)
    out.write_text(json.dumps(plans_to_json(result.plans)) + "\n", encoding="utf-8")
    print(json.dumps(result.summary()))
    return 0


def cmd_stream(args: argparse.Namespace) -> int:
    from tbmsim.stream import StreamError, StreamRequest, stream_machine

    request = StreamRequest(
        url=args.url,
        site=_site(args),
        tbm_id=args.tbm_id,
        strokes=args.strokes,
        seed=args.seed,
        first_stroke=args.first_stroke,
        api_key=args.api_key or os.environ.get("TBM_API_KEY") or None,
        model=args.model,
        operator=args.operator,
        retry_at=args.retry_at,
        stale_at=args.stale_at,
        feedback=not args.no_feedback,
    )
    try:
        report = stream_machine(request)
    except StreamError as err:
        print(f"python -m tbmsim stream: error: {err}", file=sys.stderr)
        return 1
    print(json.dumps(report.as_json()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tbmsim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p: argparse.ArgumentParser, episodes: int, seed: int) -> None:
        p.add_argument("--site", help="site config YAML (default: the docs/model.md defaults)")
        p.add_argument("--episodes", type=positive_int, default=episodes)
        p.add_argument("--seed", type=non_negative_int, default=seed, help="first episode seed")
        p.add_argument("--settings", default=None, help=f"rule settings ({RULE_SETTINGS_PATH})")

    ev = sub.add_parser("evaluate-rules", help="evaluate every rule policy on held-out seeds")
    common(ev, 100, TEST_SEED_BASE)
    ev.add_argument("--geology-log", help="CSV geology log to replay instead of random walks")
    ev.add_argument("--json", action="store_true", help="machine-readable output")
    ev.set_defaults(func=cmd_evaluate_rules)

    tu = sub.add_parser("tune-rules", help="grid-search rule parameters on training seeds")
    common(tu, 30, TRAIN_SEED_BASE)
    tu.add_argument("--out", default=str(RULE_SETTINGS_PATH), help="where to write the settings")
    tu.add_argument("--quiet", action="store_true")
    tu.set_defaults(func=cmd_tune_rules)

    pl = sub.add_parser("plot", help="plot one episode's geology and the best rule's record")
    common(pl, 1, TEST_SEED_BASE)
    pl.add_argument("--geology-log", help="CSV geology log to replay instead of random walks")
    pl.add_argument("--out", default="docs", help="folder for the PNGs")
    pl.add_argument("--first", type=non_negative_int, default=0, help="first stroke to plot")
    pl.add_argument("--last", type=positive_int, default=None, help="stroke to stop before")
    pl.set_defaults(func=cmd_plot)

    orc = sub.add_parser(
        "oracle", help="plan one episode knowing its whole future (the ceiling of any policy)"
    )
    orc.add_argument("--seed", type=non_negative_int, required=True, help="episode seed")
    orc.add_argument("--plan-out", required=True, help="JSON file for the plan of every stroke")
    orc.add_argument("--site", help="site config YAML (default: the docs/model.md defaults)")
    orc.add_argument("--window", type=positive_int, default=150,
                     help="strokes re-planned together by the search")
    orc.add_argument("--bound-iterations", type=non_negative_int, default=20_000,
                     help="subgradient steps for the upper bound (0: none)")
    orc.set_defaults(func=cmd_oracle)

    st = sub.add_parser(
        "stream", help="a simulated TBM: send every stroke to the service, carry out its advice"
    )
    st.add_argument("--url", default="http://127.0.0.1:8000", help="the service's base URL")
    st.add_argument("--site", help="the machine's true site YAML (default: the docs/model.md "
                    "defaults)")
    st.add_argument("--tbm-id", required=True, help="the machine's id in the service's ledger")
    st.add_argument("--strokes", type=positive_int, default=1000, help="strokes to bore")
    st.add_argument("--seed", type=non_negative_int, default=0, help="the episode bored")
    st.add_argument("--first-stroke", type=non_negative_int, default=0,
                    help="stroke number of the first request")
    st.add_argument("--api-key", help="X-API-Key to send (default: $TBM_API_KEY)")
    st.add_argument("--model", help="ask this model id (default: the service's choice)")
    st.add_argument("--operator", default="simulated-operator", help="name on the feedback")
    st.add_argument("--retry-at", type=non_negative_int,
                    help="send this stroke (counted from 0) twice, as after a timeout")
    st.add_argument("--stale-at", type=non_negative_int,
                    help="after this stroke, send one with a lower stroke number")
    st.add_argument("--no-feedback", action="store_true", help="send no POST /feedback")
    st.set_defaults(func=cmd_stream)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, GeologyLogError, ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
