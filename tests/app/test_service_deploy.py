"""docker-compose.yml and the Dockerfile: every command they run exists in this repository."""

from __future__ import annotations

import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from app.core.config import Settings

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text(encoding="utf-8"))
SERVICES = COMPOSE["services"]
DOCKERFILE = (ROOT / "Dockerfile").read_text(encoding="utf-8")


def _as_list(value) -> list[str]:
    return shlex.split(value) if isinstance(value, str) else list(value)


def _check_uvicorn(args: list[str]) -> None:
    target = next(a for a in args[1:] if not a.startswith("-") and ":" in a)
    module_name, attr = target.split(":")
    assert hasattr(importlib.import_module(module_name), attr), target
    assert args[args.index("--workers") + 1] == "1"


def _check_trainer(args: list[str]) -> None:
    assert args[:3] == ["python", "-m", "trainer"]
    subcommand = args[3]
    result = subprocess.run(
        [sys.executable, "-m", "trainer", subcommand, "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    for flag in (a for a in args[4:] if a.startswith("--")):
        assert flag in result.stdout, f"trainer {subcommand} has no {flag}"
    if "--preset" in args:
        preset = args[args.index("--preset") + 1]
        assert (ROOT / "trainer" / "presets" / f"{preset}.yaml").is_file()


def test_services_and_profiles():
    assert {"recommender", "postgres", "recommender-postgres", "trainer"} <= set(SERVICES)
    assert "profiles" not in SERVICES["recommender"]
    assert SERVICES["postgres"]["profiles"] == ["postgres"]
    assert SERVICES["recommender-postgres"]["profiles"] == ["postgres"]
    assert SERVICES["trainer"]["profiles"] == ["trainer"]
    assert set(COMPOSE["volumes"]) >= {"recommender-data", "postgres-data"}


@pytest.mark.parametrize("name", ["recommender", "recommender-postgres"])
def test_service_commands_exist(name):
    service = SERVICES[name]
    args = _as_list(service["command"])
    assert args[0] == "uvicorn"
    _check_uvicorn(args)
    env = service["environment"]
    known = {f"TBM_{field.upper()}" for field in Settings.model_fields}
    assert set(env) <= known, set(env) - known
    for volume in service["volumes"]:
        source = volume.split(":")[0]
        if source.startswith("."):
            assert (ROOT / source).is_dir(), volume
        else:
            assert source in COMPOSE["volumes"], volume


def test_sqlite_service_keeps_its_database_on_a_volume():
    service = SERVICES["recommender"]
    url = service["environment"]["TBM_DATABASE_URL"]
    assert url.startswith("sqlite:////srv/data/")
    assert "recommender-data:/srv/data" in service["volumes"]


def test_postgres_service_is_what_the_app_points_at():
    url = SERVICES["recommender-postgres"]["environment"]["TBM_DATABASE_URL"]
    match = re.fullmatch(r"postgresql\+psycopg://(\w+):(.+)@postgres:5432/(\w+)", url)
    assert match, url
    pg_env = SERVICES["postgres"]["environment"]
    assert match.group(1) == pg_env["POSTGRES_USER"]
    assert match.group(3) == pg_env["POSTGRES_DB"]
    assert match.group(2) == pg_env["POSTGRES_PASSWORD"]
    assert SERVICES["recommender-postgres"]["depends_on"]["postgres"]["condition"] == (
        "service_healthy"
    )
    importlib.import_module("psycopg")


def test_trainer_command_exists():
    service = SERVICES["trainer"]
    _check_trainer(_as_list(service["entrypoint"]) + _as_list(service["command"]))


def test_dockerfile_installs_the_same_pins_and_copies_what_exists():
    pyproject = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    torch_pin = re.search(r'"torch==([^"]+)"', pyproject).group(1)
    assert f"pip install torch=={torch_pin} --index-url https://download.pytorch.org/whl/cpu" in (
        DOCKERFILE
    )
    assert "pip install ." in DOCKERFILE
    for line in DOCKERFILE.splitlines():
        if line.startswith("COPY "):
            *sources, _target = line.split()[1:]
            for source in sources:
                assert (ROOT / source).exists(), f"Dockerfile copies missing {source}"
    cmd = re.search(r"^CMD (\[.*\])$", DOCKERFILE, re.M).group(1)
    _check_uvicorn(yaml.safe_load(cmd))


def test_dockerfile_build_time_python_runs(tmp_path):
    # The image fills numba's cache at build time; the command must work against this tree.
    snippets = re.findall(r'python -c "([^"]+)"', DOCKERFILE.split("USER ")[0])
    assert snippets, "the Dockerfile no longer warms the kernels at build time"
    cache = tmp_path / "numba-cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    for code in snippets:
        subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT)
    assert any(cache.rglob("*.nbi")), "nothing was cached where NUMBA_CACHE_DIR points"
    # ... and the service's user must be able to read (and extend) that cache.
    cache_dir = re.search(r"^ENV NUMBA_CACHE_DIR=(\S+)$", DOCKERFILE, re.M).group(1)
    chown = re.search(r"chown -R tbm ([^\n]+)", DOCKERFILE).group(1).split()
    assert cache_dir in chown
