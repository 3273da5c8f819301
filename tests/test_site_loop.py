"""docs/site-loop.md, "From a new TBM to a site-trained model", run as written on a tiny site:
every step is the documented command in its own process, against a real uvicorn.

    site.yaml -> trainer train --site -> serve -> tbmsim stream (the machine) -> history
      -> trainer calibrate -> trainer retrain --promote -> POST /models/reload -> GET /models
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
import yaml
from recipe_support import TINY_RECIPE
from service_fixtures import free_port, stop, wait_ready

from tbmsim.config import SiteConfig, load_config, save_config

ROOT = Path(__file__).resolve().parents[1]
pytest.importorskip("app.main", reason="the service (app/)")
pytestmark = pytest.mark.slow


def _run(*args: str) -> str:
    done = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, env={**os.environ, "TBM_API_KEY": ""})
    assert done.returncode == 0, f"{' '.join(args)}\n{done.stdout}\n{done.stderr}"
    return done.stdout


def _get(url: str, method: str = "GET"):
    request = urllib.request.Request(url, method=method, data=b"" if method == "POST" else None)
    with urllib.request.urlopen(request, timeout=30) as reply:
        return json.loads(reply.read())


def _sets() -> list[str]:
    return [arg for pair in (("--set", s) for s in TINY_RECIPE) for arg in pair]


def test_the_site_loop_from_the_first_stroke_to_a_promoted_model(tmp_path):
    # The site engineer's description of the machine, and the machine as it really is: its
    # cutters last a quarter as long as the engineer guessed.
    site = SiteConfig(cutterhead_diameter=1.0, strokes_per_episode=40)
    true_life = site.cutter_life / 4
    save_config(site, tmp_path / "site.yaml")
    # The machine bores on past one training episode's length.
    machine = site.with_overrides(cutter_life=true_life, strokes_per_episode=1000)
    save_config(machine, tmp_path / "machine.yaml")
    models = tmp_path / "models"

    _run("trainer", "train", "--site", str(tmp_path / "site.yaml"), *_sets(),
         "--test-episodes", "3", "--out", str(models), "--model-id", "small-tbm-0", "--quiet")
    (models / "DEFAULT").write_text("small-tbm-0\n", encoding="utf-8")

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    database = f"sqlite:///{tmp_path / 'service.sqlite'}"
    log = (tmp_path / "uvicorn.log").open("wb")
    environment = {**os.environ, "TBM_MODELS_DIR": str(models), "TBM_DATABASE_URL": database}
    for name in ("TBM_API_KEY", "TBM_ACTIVE_MODEL", "TBM_FLEET"):
        environment.pop(name, None)
    server = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1", "--port",
         str(port), "--no-access-log"], cwd=ROOT, env=environment, stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        wait_ready(port, server)
        report = json.loads(_run(
            "tbmsim", "stream", "--url", url, "--site", str(tmp_path / "machine.yaml"),
            "--tbm-id", "SMALL-1", "--strokes", "600", "--seed", "7", "--first-stroke", "10",
            "--retry-at", "100", "--stale-at", "200",
        ))
        assert report["strokes"] == 600 and report["last_stroke"] == 609
        assert report["retry"] == {"stroke": 110, "status": 200, "same_answer": True}
        assert report["stale"] == {"stroke": 9, "status": 409}
        assert sum(report["decisions"].values()) == 600
        # The history stays one line per stroke: the retry and the stale stroke added none.
        (machine,) = [t for t in _get(f"{url}/history/tbms") if t["tbm_id"] == "SMALL-1"]
        assert machine["recommendations"] == 600 and machine["last_stroke"] == 609

        _run("trainer", "calibrate", "--feedback", database, "--tbm-id", "SMALL-1",
             "--site", str(tmp_path / "site.yaml"), "--out", str(tmp_path / "calibrated.yaml"))
        calibrated = load_config(tmp_path / "calibrated.yaml")
        assert calibrated.cutter_life == pytest.approx(true_life, rel=0.05)

        printed = _run(
            "trainer", "retrain", "small-tbm-0", "--feedback", database,
            "--site", str(tmp_path / "calibrated.yaml"), *_sets(), "--max-minutes", "5",
            "--test-episodes", "3", "--promote", "--out", str(models),
        )
        child = json.loads((models / "small-tbm-0-r1" / "manifest.json").read_text())
        versus = child["retrain"]["versus_parent"]
        promoted = (models / "DEFAULT").read_text().strip() == "small-tbm-0-r1"
        assert promoted == (versus["paired_difference"]["ci95_low"] >= 0)
        assert ("promoted:" if promoted else "not promoted:") in printed
        assert child["retrain"]["site_file"] == str(tmp_path / "calibrated.yaml")
        assert len(child["retrain"]["feedback_ids"]) == 600

        listed = _get(f"{url}/models/reload", method="POST")
        assert listed["errors"] == {}
        assert {m["id"] for m in listed["models"]} >= {"small-tbm-0", "small-tbm-0-r1"}
        assert listed["active_model"] == ("small-tbm-0-r1" if promoted else "small-tbm-0")
        assert yaml.safe_load((models / "small-tbm-0-r1" / "site.yaml").read_text()) \
            == calibrated.model_dump(mode="json")
    finally:
        stop(server)
        log.close()
