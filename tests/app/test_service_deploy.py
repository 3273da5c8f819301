"""docker-compose.yml and the Dockerfile: every command they run exists in this repository."""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from sqlalchemy.engine import make_url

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
    # The trainer profile brings the site's PostgreSQL for its Optuna workers.
    assert SERVICES["postgres"]["profiles"] == ["postgres", "trainer"]
    assert SERVICES["recommender-postgres"]["profiles"] == ["postgres"]
    assert SERVICES["trainer"]["profiles"] == ["trainer"]
    assert SERVICES["optimizer"]["profiles"] == ["trainer"]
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


@pytest.mark.parametrize("name", ["trainer", "optimizer"])
def test_trainer_command_exists(name):
    service = SERVICES[name]
    _check_trainer(_as_list(service["entrypoint"]) + _as_list(service["command"]))


def _parse_trainer(args: list[str]) -> argparse.Namespace:
    """``args`` (``python -m trainer ...``) as the trainer's own parser reads them."""
    from trainer.__main__ import build_parser

    assert args[:3] == ["python", "-m", "trainer"], args
    try:
        return build_parser().parse_args(args[3:])
    except SystemExit:
        pytest.fail(f"the trainer refuses: {' '.join(args)}")


def _mounted(service: dict, path: str) -> bool:
    """Whether ``path`` in the container lies on a volume of ``service`` whose source exists."""
    for volume in service.get("volumes", []):
        source, target = volume.split(":")[:2]
        if path == target or path.startswith(target.rstrip("/") + "/"):
            return source in COMPOSE["volumes"] or (ROOT / source).is_dir()
    return False


def test_optimizer_workers_share_the_compose_postgres():
    service = SERVICES["optimizer"]
    args = _parse_trainer(_as_list(service["entrypoint"]) + _as_list(service["command"]))
    assert args.command == "optimize" and not args.report
    url = make_url(args.storage)
    pg_env = SERVICES["postgres"]["environment"]
    assert (url.drivername, url.host, url.port) == ("postgresql+psycopg", "postgres", 5432)
    assert (url.username, url.database) == (pg_env["POSTGRES_USER"], pg_env["POSTGRES_DB"])
    # The URL is printed and written into presets: the password comes from libpq's PGPASSWORD.
    assert url.password is None
    assert service["environment"]["PGPASSWORD"] == pg_env["POSTGRES_PASSWORD"]
    assert service["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert _mounted(service, str(args.output)), "the best preset would stay in the container"
    assert "--storage" in service["entrypoint"] and "--storage" not in service["command"]


def _documented_compose_runs() -> list[tuple[str, list[str]]]:
    """Every ``docker compose ... run ... SERVICE ARGS`` in the compose file's header and in
    docs/trainer.md, as (where, service + ARGS); a trailing backslash continues a line."""
    found = []
    for path in (ROOT / "docker-compose.yml", ROOT / "docs" / "trainer.md"):
        text = path.read_text(encoding="utf-8")
        if path.suffix == ".yml":
            text = "\n".join(line[1:] for line in text.splitlines() if line.startswith("#"))
        text = re.sub(r"\\\n\s*#?", " ", text)
        for line in text.splitlines():
            command = line.split("  #")[0].strip()
            if not command.startswith("docker compose "):
                continue
            words = shlex.split(command)
            if "run" not in words:
                continue
            after_run = words[words.index("run") + 1:]
            while after_run and after_run[0].startswith("-"):
                after_run = after_run[1:]
            found.append((f"{path.name}: {line.strip()}", after_run))
    return found


def test_documented_compose_runs_are_commands_the_trainer_takes():
    runs = _documented_compose_runs()
    optimizer_runs = [(where, args) for where, args in runs if args[0] == "optimizer"]
    assert len(optimizer_runs) >= 4, "the compose file and docs/trainer.md show optimize workers"
    for where, (name, *args) in runs:
        service = SERVICES[name]
        assert "trainer" in service["profiles"], where
        # `run SERVICE ARGS` replaces the service's command and keeps its entrypoint.
        parsed = _parse_trainer(_as_list(service["entrypoint"]) + args)
        for flag in ("--output", "--out"):
            if flag in args:  # what the command writes must outlive the container
                assert _mounted(service, args[args.index(flag) + 1]), where
    # Workers of one study (in one file's example) need their own sampler seeds.
    seeds: dict[tuple[str, str], list[int]] = {}
    for where, args in optimizer_runs:
        parsed = _parse_trainer(_as_list(SERVICES["optimizer"]["entrypoint"]) + args[1:])
        if not parsed.report:
            seeds.setdefault((where.split(":")[0], parsed.study), []).append(parsed.seed)
    assert any(len(study) >= 2 for study in seeds.values()), seeds
    assert all(len(set(study)) == len(study) for study in seeds.values()), seeds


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
    # Every kernel a request can run is in it, so that a container's first requests load them
    # instead of compiling (seconds each).
    cached = {path.name.split("-")[0] for path in cache.rglob("*.nbi")}
    assert _request_kernels() <= cached, sorted(_request_kernels() - cached)
    # ... and the service's user must be able to read (and extend) that cache.
    cache_dir = re.search(r"^ENV NUMBA_CACHE_DIR=(\S+)$", DOCKERFILE, re.M).group(1)
    chown = re.search(r"chown -R tbm ([^\n]+)", DOCKERFILE).group(1).split()
    assert cache_dir in chown


def _request_kernels() -> set[str]:
    """``module.function`` of each cached numba kernel in the modules behind POST /recommend
    (inlined ones are compiled into their callers, not cached on their own)."""
    import importlib

    from numba.core.registry import CPUDispatcher

    names = set()
    for module_name in (
        "tbmsim.actions", "tbmsim.candidates", "tbmsim.rollout", "tbmsim.checkpoint.networks"
    ):
        module = importlib.import_module(module_name)
        for name, value in vars(module).items():
            if (
                isinstance(value, CPUDispatcher)
                and value.__module__ == module_name
                and value.targetoptions.get("inline") != "always"
            ):
                names.add(f"{module_name.rsplit('.', 1)[-1]}.{name}")
    return names
