"""The figures of docs/reliability.md: runs tests/reliability and gathers what each test counted.

    python bench/reliability_summary.py [--out bench/results/reliability.json] [--load FILE]

Runs ``pytest tests/reliability`` with ``TBM_RELIABILITY_SUMMARY_DIR`` set, so that each test
writes the figures it counted (writes acknowledged and found, faults injected, inputs tried,
statuses seen) as JSON; PostgreSQL cases run when ``TBM_TEST_POSTGRES_URL`` is set. It adds the
latest ``bench/load.py`` result (``--load``, default ``bench/results/load.json``), writes one
JSON and prints the tables the document quotes. The pytest exit status is passed on: figures
from a failing run are written but say ``"tests_passed": false``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def durability_table(figures: dict) -> list[str]:
    rows = ["| backend | servers / writers | SIGKILLs | acknowledged plans / feedback | "
            "refused connections retried | rows lost | rows changed | integrity_check |",
            "|---|---|---|---|---|---|---|---|"]
    for name in sorted(k for k in figures if k.startswith("durability_")):
        f = figures[name]
        rows.append(
            f"| {f['backend']} | {f['server_processes']} / {f['writer_processes']} | "
            f"{f['sigkills']} | {f['acknowledged_recommendations']} / "
            f"{f['acknowledged_feedback']} | {f['refused_connections_retried']} | "
            f"{f['rows_lost']} | {f['rows_changed']} | {f['integrity_check'] or 'n/a'} |"
        )
    return rows


def bad_input_table(figures: dict) -> list[str]:
    rows = ["| backend | inputs tried | statuses | 500s | stored rows changed |",
            "|---|---|---|---|---|"]
    for name in sorted(k for k in figures if k.startswith("bad_input_")):
        f = figures[name]
        statuses = ", ".join(f"{k}: {v}" for k, v in sorted(f["statuses"].items()))
        rows.append(f"| {name.removeprefix('bad_input_')} | {f['inputs_tried']} | {statuses} | "
                    f"{f['server_errors']} | {f['rows_changed']} |")
    return rows


def load_table(load: dict) -> list[str]:
    rows = ["| clients | req/s | recommend p50 / p99 ms | feedback p50 / p99 ms | errors | "
            "server RSS start -> end KiB (growth %) |",
            "|---|---|---|---|---|---|"]
    for level in load["levels"]:
        rss = level["server_rss_kib"]
        rows.append(
            f"| {level['clients']} | {level['requests_per_s']:.0f} | "
            f"{_fmt(level['recommend'].get('p50_ms'))} / {_fmt(level['recommend'].get('p99_ms'))}"
            f" | {_fmt(level['feedback'].get('p50_ms'))} / {_fmt(level['feedback'].get('p99_ms'))}"
            f" | {level['errors']} | {rss['start']} -> {rss['end']} ({_fmt(rss['growth_pct'])}) |"
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/reliability.json")
    parser.add_argument("--load", type=Path, default=ROOT / "bench/results/load.json")
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="reliability-figures-"))
    env = {**os.environ, "TBM_RELIABILITY_SUMMARY_DIR": str(folder)}
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "tests/reliability", "-q", "-p", "no:cacheprovider"],
        cwd=ROOT, env=env, timeout=600, check=False,
    )
    figures = {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}
    load = json.loads(args.load.read_text()) if args.load.is_file() else None
    summary = {
        "command": "python bench/reliability_summary.py " + " ".join(sys.argv[1:]),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "tests_passed": run.returncode == 0,
        "postgres": bool(os.environ.get("TBM_TEST_POSTGRES_URL")),
        "figures": figures,
        "load": load,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print("\n".join(durability_table(figures)), end="\n\n")
    print("\n".join(bad_input_table(figures)), end="\n\n")
    if "stateful_schemathesis" in figures:
        s = figures["stateful_schemathesis"]
        print(f"stateful schemathesis: {s['calls']} calls, {s['server_errors']} server errors")
    hostile = sorted(k for k in figures if k.startswith("hostile_"))
    print(f"hostile checkpoint tests with figures: {', '.join(hostile)}")
    if load:
        print("\n".join(load_table(load)))
    print(f"wrote {args.out}")
    return run.returncode


if __name__ == "__main__":
    raise SystemExit(main())
