"""``bench/load.py`` runs end to end in a short configuration and its JSON holds what
docs/reliability.md quotes. Timings are not checked (benchmarks never assert them); what is
checked is that nothing failed, every acknowledged write is stored, and one access line was
written per request."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

from reliability_support import ACTIVE_ID, ROOT


def test_load_bench_short_run(rel_models, tmp_path):
    out = tmp_path / "load.json"
    # Its own session: if it hangs, the uvicorn it started goes down with it.
    bench = subprocess.Popen(
        [sys.executable, str(ROOT / "bench/load.py"), "--models-dir", str(rel_models),
         "--seconds", "0.5", "--warmup-seconds", "0.2", "--clients", "1,16",
         "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )
    try:
        _, stderr = bench.communicate(timeout=120)
    finally:
        if bench.poll() is None:
            os.killpg(bench.pid, signal.SIGKILL)
            bench.wait(timeout=10)
    assert bench.returncode == 0, stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["model"]["id"] == ACTIVE_ID
    assert [level["clients"] for level in data["levels"]] == [1, 16]
    for level in data["levels"]:
        assert level["errors"] == 0, level["errors_by_kind"]
        assert level["recommend"]["count"] > 0 and level["feedback"]["count"] > 0
        assert {"p50_ms", "p99_ms", "per_s"} <= set(level["recommend"])
        assert level["server_rss_kib"]["start"] > 0
    assert data["stored"]["all_stored"] is True
    assert data["access_log"]["one_line_per_request"] is True
    assert data["targets"]["zero_errors"] is True
