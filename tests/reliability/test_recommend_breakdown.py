"""``bench/recommend_breakdown.py`` runs its variants end to end in a short configuration: every
variant answers every request with 200, and the JSON holds each variant's medians and its
difference to the service. Timings are not checked (benchmarks never assert them)."""

from __future__ import annotations

import json
import subprocess
import sys

from reliability_support import ACTIVE_ID, ROOT

VARIANTS = ["service", "no-middleware", "advice-cached", "store-inline", "store-skipped", "bare"]


def test_breakdown_short_run(rel_models, tmp_path):
    out = tmp_path / "breakdown.json"
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench/recommend_breakdown.py"), "--models-dir",
         str(rel_models), "--requests", "20", "--rounds", "2", "--database-dir", str(tmp_path),
         "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["model"]["id"] == ACTIVE_ID
    assert list(report["variants"]) == VARIANTS
    for name, figures in report["variants"].items():
        assert len(figures["per_round"]) == 2, name
        assert figures["cpu_ms"] > 0 and figures["wall_ms"] > 0, name
    assert set(report["service_minus_variant"]) == set(VARIANTS) - {"service"}
    assert "--requests 20" in report["command"]


def test_breakdown_refuses_an_unknown_variant(rel_models, tmp_path):
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench/recommend_breakdown.py"), "--models-dir",
         str(rel_models), "--variants", "service,warp-drive", "--out", str(tmp_path / "x.json")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2
    assert "--variants: unknown ['warp-drive']" in done.stderr
    assert not (tmp_path / "x.json").exists()
