"""bench/planner.py loaded as a module for its tests (bench/ is a folder of scripts, not a
package)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[2]


def planner_bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_planner", ROOT / "bench" / "planner.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
