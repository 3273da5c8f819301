"""What the research scripts write: a JSON report that names the command which made it."""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["command_line", "save_report"]


def command_line(module: str, argv: Sequence[str] | None) -> str:
    """The command that ran ``module`` with ``argv`` (None: this process's own arguments), as
    a report quotes it so that anyone can run it again."""
    return f"python -m {module} " + shlex.join(sys.argv[1:] if argv is None else argv)


def save_report(path: Path, report: dict) -> None:
    """Write the report as JSON and print it without its per-seed rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(json.dumps({k: v for k, v in report.items() if k != "per_seed"}))
