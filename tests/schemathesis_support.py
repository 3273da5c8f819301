"""What the schemathesis tests share (tests/app, tests/reliability): every check schemathesis
has, and the configuration of ``schemathesis.toml`` at the repository root, the same file the
command line reads there. Its only exceptions are rules the operations' 422 and 409 responses
document because JSON Schema cannot state them (the file says which and why); no check is left
out here."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from schemathesis.checks import CHECKS as REGISTRY
from schemathesis.checks import load_all_checks
from schemathesis.config import SchemathesisConfig

ROOT = Path(__file__).resolve().parents[1]
CONFIG_FILE = ROOT / "schemathesis.toml"

load_all_checks()
CHECKS = REGISTRY.get_all()
"""Every check, as ``--checks all`` runs them."""

CHECK_NAMES = REGISTRY.get_all_names()
PHASES = ("examples", "coverage", "fuzzing", "stateful")


def config(api_key: str | None = None) -> SchemathesisConfig:
    """The file's configuration; with ``api_key``, sent as ``-H "X-API-Key: ..."`` would be
    (generation then knows the header is given and never counts leaving it out as the
    schema violation under test)."""
    loaded = SchemathesisConfig.from_path(CONFIG_FILE)
    if api_key is not None:
        loaded.projects.default.update(headers={"X-API-Key": api_key})
    return loaded


def run_cli(
    spec_url: str, api_key: str | None, max_examples: int, seed: int, report: Path
) -> subprocess.CompletedProcess[str]:
    """``schemathesis run`` as an integrator runs it: all checks, all phases, from the root."""
    command = [
        str(Path(sys.executable).with_name("schemathesis")),
        "run",
        spec_url,
        "--checks",
        "all",
        "--phases",
        ",".join(PHASES),
        "--max-examples",
        str(max_examples),
        "--seed",
        str(seed),
        # Without this the command line keeps the examples it found in .hypothesis/ at the
        # repository root and replays them in the next run: each run would depend on the ones
        # before it (a clean clone's first run does not), not on its seed alone.
        "--generation-database",
        "none",
        "--report",
        "junit",
        "--report-junit-path",
        str(report),
        "--no-color",
    ]
    if api_key is not None:
        command += ["-H", f"X-API-Key: {api_key}"]
    environment = {k: v for k, v in os.environ.items() if not k.startswith("SCHEMATHESIS_")}
    return subprocess.run(
        command, cwd=ROOT, env=environment, capture_output=True, text=True, timeout=600
    )
