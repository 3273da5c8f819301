"""Stateful property-based tests: schemathesis follows the served spec's OpenAPI links from
``POST /recommend`` (its ``recommendation_id`` and ``tbm_id``) into feedback and the history
views, from ``POST /feedback`` into its listing and export, and from ``/history/tbms`` to a
machine's history, with the key and every check (``schemathesis_support.CHECKS``). The last test
runs the command line an integrator would: all checks, all phases, a real server with a key.
Hypothesis runs derandomized, so the run (and the figures it writes) are the same each time.
"""

from __future__ import annotations

import contextlib
import copy
import json
import re
import sqlite3

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from reliability_support import API_KEY, DEFAULT_N, start_server
from schemathesis_support import CHECKS, config, run_cli
from service_fixtures import free_port, stop, wait_ready

from app.core.config import Settings
from app.main import create_app

FEEDBACK_OP = "create_feedback_feedback_post"


def test_linked_sequences_find_no_server_error(rel_models, tmp_path, figures):
    app = create_app(
        Settings(
            models_dir=rel_models,
            database_url=f"sqlite:///{tmp_path / 'stateful.sqlite'}",
            api_key=API_KEY,
            log_level="WARNING",
        )
    )
    # Read from the started app (from_asgi runs its lifespan): the links and cutter counts are
    # the served ones. Schemathesis reads ``model`` and ``tbm_id`` as references to resources
    # that no operation creates and then never starts a sequence at /recommend; without them
    # the active model answers and ``before_call`` names one of two machines (the stateless
    # tests and the command line below send every field).
    served = schemathesis.openapi.from_asgi("/openapi.json", app, config=config(API_KEY))
    spec = copy.deepcopy(served.raw_schema)
    request = spec["components"]["schemas"]["RecommendRequest"]
    for field in ("model", "tbm_id"):
        del request["properties"][field]
    request["anyOf"] = [b for b in request["anyOf"] if "model" not in b.get("required", [])]
    for branch in request["anyOf"]:
        branch["properties"].pop("model", None)
    schema = schemathesis.openapi.from_dict(spec, config=config(API_KEY))
    schema.app = app
    seen: dict[str, int] = {}
    issued: set[str] = set()
    linked: list[str] = []

    database = tmp_path / "stateful.sqlite"

    class Machine(schema.as_state_machine()):
        def setup(self):
            # Each scenario starts from empty tables: what the links draw from (lists of
            # machines, say) must not grow from one scenario to the next, or Hypothesis finds
            # its own replays inconsistent.
            with contextlib.closing(sqlite3.connect(database, timeout=10)) as conn, conn:
                for table in ("feedback", "recommendations"):
                    with contextlib.suppress(sqlite3.OperationalError):  # before the first call
                        conn.execute(f"DELETE FROM {table}")

        def before_call(self, case):
            # Two machines only, so that histories have several strokes to follow.
            body = case.body
            if case.path == "/recommend" and isinstance(body, dict):
                body["tbm_id"] = f"S{len(str(body)) % 2}"
            if (
                case.path == "/feedback"
                and case.method == "POST"
                and isinstance(body, dict)
                and body.get("recommendation_id") in issued
            ):
                linked.append(body["recommendation_id"])

        def after_call(self, response, case):
            key = f"{case.method} {case.path} {response.status_code}"
            seen[key] = seen.get(key, 0) + 1
            if case.path == "/recommend" and response.status_code == 200:
                issued.add(json.loads(response.content)["recommendation_id"])
            body = case.body if isinstance(case.body, dict) else {}
            if case.path == "/feedback" and case.method == "POST" and response.status_code == 201:
                # Only a recommendation id carried over by the link can be accepted.
                assert json.loads(response.content)["recommendation_id"] == body.get(
                    "recommendation_id"
                )

        def validate_response(self, response, case, additional_checks=None, **kwargs):
            case.validate_response(response, checks=CHECKS)

    Machine.run(
        settings=settings(
            max_examples=20,
            stateful_step_count=6,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
    )
    assert seen.get("POST /recommend 200", 0) > 0, sorted(seen.items())
    # Whether Hypothesis follows the feedback link in a run depends on the service's answers
    # (fresh ids and timestamps), so the links themselves are also followed by hand, once,
    # exactly as the spec states them: a recommendation's id must make feedback that is then
    # listed and exported.
    spec = app.openapi()
    to_feedback = spec["paths"]["/recommend"]["post"]["responses"]["200"]["links"]
    from_feedback = spec["paths"]["/feedback"]["post"]["responses"]["201"]["links"]
    with TestClient(app) as client:
        recommendation = client.post(
            "/recommend", json={"cutter_life": [0.5] * DEFAULT_N}, headers={"X-API-Key": API_KEY}
        )
        assert recommendation.status_code == 200
        body = {
            field: follow(expression, recommendation.json())
            for field, expression in to_feedback["FeedbackOnIt"]["requestBody"].items()
        }
        feedback = client.post(
            "/feedback", json={**body, "decision": "accepted"}, headers={"X-API-Key": API_KEY}
        )
        assert feedback.status_code == 201, feedback.text
        for link, path in (("Listed", "/feedback"), ("Exported", "/feedback/export")):
            query = {
                name.removeprefix("query."): follow(expression, feedback.json())
                for name, expression in from_feedback[link]["parameters"].items()
            }
            listed = client.get(path, params=query, headers={"X-API-Key": API_KEY})
            assert listed.status_code == 200
            assert recommendation.json()["recommendation_id"] in listed.text
    figures(
        "stateful_schemathesis",
        {
            "calls": sum(seen.values()),
            "by_operation_and_status": dict(sorted(seen.items())),
            "server_errors": sum(v for k, v in seen.items() if k.endswith(" 500")),
            "feedback_on_linked_ids": len(linked),
        },
    )


def follow(expression: str, response_body: dict) -> object:
    """The value an OpenAPI runtime expression ``$response.body#/a/b`` names in a body."""
    prefix = "$response.body#"
    assert expression.startswith(prefix), expression
    value: object = response_body
    for part in expression.removeprefix(prefix).strip("/").split("/"):
        assert isinstance(value, dict)
        value = value[part]
    return value


def test_the_command_line_with_all_checks_and_phases_finds_nothing(rel_models, tmp_path, figures):
    """The issue's command (fewer examples), against uvicorn with a key and two cutter counts."""
    port = free_port()
    server = start_server(
        port,
        f"sqlite:///{tmp_path / 'cli.sqlite'}",
        rel_models,
        tmp_path / "server.log",
        TBM_API_KEY=API_KEY,
        TBM_LOG_LEVEL="WARNING",
    )
    try:
        wait_ready(port, server)
        run = run_cli(
            f"http://127.0.0.1:{port}/openapi.json",
            API_KEY,
            max_examples=8,
            seed=20261215,
            report=tmp_path / "junit.xml",
        )
    finally:
        stop(server)
    output = run.stdout + run.stderr
    assert run.returncode == 0, output[-6000:]
    assert "No issues found" in output, output[-6000:]
    # Every phase ran, the stateful one along the served links.
    for phase in ("Examples", "Coverage", "Fuzzing", "Stateful"):
        assert re.search(rf"✅ +{phase}", output), (phase, output[-3000:])
    links = re.search(r"API Links: +(\d+) covered", output)
    assert links is not None and int(links.group(1)) > 0, output[-3000:]
    cases = re.search(r"(\d+) generated, (\d+) passed", output)
    figures(
        "schemathesis_cli",
        {"generated": int(cases.group(1)) if cases else None, "links_covered": int(links.group(1))},
    )
