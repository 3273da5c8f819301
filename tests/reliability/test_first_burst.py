"""``bench/first_burst.py`` runs end to end in a short configuration: the service starts fresh,
answers the one-client requests and the burst, and the JSON counts every answer. Timings are not
checked (benchmarks never assert them); that every answer is 200 is, since the service must not
refuse a stroke sent in order."""

from __future__ import annotations

import json
import subprocess
import sys

from reliability_support import ACTIVE_ID, ROOT


def test_first_burst_short_run(rel_models, tmp_path):
    out = tmp_path / "first_burst.json"
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench/first_burst.py"), "--models-dir", str(rel_models),
         "--starts", "1", "--first", "5", "--burst", "24", "--clients", "4",
         "--database-dir", str(tmp_path), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["model"]["id"] == ACTIVE_ID
    assert report["answers_not_200"] == 0
    (run,) = report["runs"]
    assert run["one_client"]["statuses"] == {"200": 5}
    assert run["burst"]["statuses"] == {"200": 24}
    assert len(run["burst"]["first_of_each_connection_ms"]) == 4
    assert "--burst 24" in report["command"]


def test_first_burst_refuses_a_count_below_one(rel_models, tmp_path):
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench/first_burst.py"), "--models-dir", str(rel_models),
         "--clients", "0", "--out", str(tmp_path / "x.json")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2
    assert "--clients: at least 1" in done.stderr
    assert not (tmp_path / "x.json").exists()
