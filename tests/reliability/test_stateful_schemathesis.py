"""Stateful property-based tests: schemathesis follows OpenAPI links from ``POST /recommend``
(its ``recommendation_id`` and ``tbm_id``) into feedback and the history views, and from
``POST /feedback`` into its listing, with the key; no 500, only documented statuses.

The links are added to a copy of the app's spec here rather than in the routes: they are a
testing aid, and the served spec stays as the service engineer wrote it. Hypothesis runs
derandomized, so the run (and the figures it writes) are the same each time.
"""

from __future__ import annotations

import contextlib
import copy
import json
import sqlite3

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from reliability_support import ACTIVE_ID, API_KEY, DEFAULT_N, SMALL_ID, SMALL_N
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from app.core.config import Settings
from app.main import create_app

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]
FEEDBACK_OP = "create_feedback_feedback_post"


def with_links(spec: dict) -> dict:
    spec = copy.deepcopy(spec)
    # Schemathesis reads ``model`` and ``tbm_id`` as references to resources that no operation
    # creates and then never starts a sequence at /recommend. Here the active model answers and
    # ``before_call`` names one of two machines; the stateless tests in tests/app send every
    # field with generated values.
    for field in ("model", "tbm_id"):
        del spec["components"]["schemas"]["RecommendRequest"]["properties"][field]
    rec = spec["paths"]["/recommend"]["post"]["responses"]["200"]
    rec["links"] = {
        "FeedbackOnIt": {
            "operationId": FEEDBACK_OP,
            "requestBody": {"recommendation_id": "$response.body#/recommendation_id"},
        },
        "ItsFeedback": {
            "operationId": "list_feedback_feedback_get",
            "parameters": {"query.recommendation_id": "$response.body#/recommendation_id"},
        },
        "MachineLatest": {
            "operationId": "latest_history_latest_get",
            "parameters": {"query.tbm_id": "$response.body#/tbm_id"},
        },
        "MachineLife": {
            "operationId": "life_history_life_get",
            "parameters": {"query.tbm_id": "$response.body#/tbm_id"},
        },
    }
    fb = spec["paths"]["/feedback"]["post"]["responses"]["201"]
    fb["links"] = {
        "Listed": {
            "operationId": "list_feedback_feedback_get",
            "parameters": {"query.recommendation_id": "$response.body#/recommendation_id"},
        },
        "Exported": {
            "operationId": "export_feedback_feedback_export_get",
            "parameters": {"query.recommendation_id": "$response.body#/recommendation_id"},
        },
    }
    return spec


def test_linked_sequences_find_no_server_error(rel_models, tmp_path, figures):
    app = create_app(
        Settings(
            models_dir=rel_models,
            database_url=f"sqlite:///{tmp_path / 'stateful.sqlite'}",
            api_key=API_KEY,
            log_level="WARNING",
        )
    )
    schema = schemathesis.openapi.from_dict(with_links(app.openapi()))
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
            # A random cutter vector almost never has the model's length; half the generated
            # states are cut or padded to it so that sequences get past POST /recommend.
            body = case.body
            if case.path == "/recommend" and isinstance(body, dict):
                body["tbm_id"] = f"S{len(str(body)) % 2}"
            # A generated decision and plan rarely agree ("modified" needs a performed plan,
            # the others refuse one). Where the link carried a real recommendation id over (a
            # generated one is never among those issued), the rest of the body is made
            # consistent, so that a followed link reaches 201.
            if (
                case.path == "/feedback"
                and case.method == "POST"
                and isinstance(body, dict)
                and body.get("recommendation_id") in issued
            ):
                linked.append(body["recommendation_id"])
                body["decision"] = "rejected"
                body.pop("performed", None)
                for text in ("operator", "comment"):
                    value = body.get(text)
                    if not isinstance(value, str) or "\x00" in value or len(value) > 200:
                        body.pop(text, None)
            if case.path in ("/recommend", "/evaluate") and isinstance(body, dict):
                life = body.get("cutter_life")
                if isinstance(life, list) and len(life) % 2 == 0:
                    n = SMALL_N if body.get("model") == SMALL_ID else DEFAULT_N
                    body["cutter_life"] = (life + [0.5] * n)[:n]
                    body["blocky_broken"] = [
                        i for i in body.get("blocky_broken", []) if isinstance(i, int) and i < n
                    ]
                    if body.get("model") not in (SMALL_ID, ACTIVE_ID):
                        body.pop("model", None)

        def get_call_kwargs(self, case):
            return {"headers": {"X-API-Key": API_KEY}}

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
    assert seen.get("POST /recommend 200", 0) > 0
    # Whether Hypothesis follows the feedback link in a run depends on the service's answers
    # (fresh ids and timestamps), so the links themselves are also followed by hand, once,
    # exactly as the spec states them: a recommendation's id must make feedback that is then
    # listed and exported.
    spec = with_links(app.openapi())
    to_feedback = spec["paths"]["/recommend"]["post"]["responses"]["200"]["links"]
    from_feedback = spec["paths"]["/feedback"]["post"]["responses"]["201"]["links"]
    with TestClient(app) as client:
        recommendation = client.post("/recommend", json={"cutter_life": [0.5] * DEFAULT_N})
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
            listed = client.get(path, params=query)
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
