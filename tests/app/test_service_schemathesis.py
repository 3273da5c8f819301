"""Property-based tests against the OpenAPI spec: no 500, no undocumented status code, and
every response matches its documented content type and schema.

``positive_data_acceptance`` is not among the checks: a schema-valid ``cutter_life`` of the
wrong length for the model is rightly a 422 (the cutter count is the model's, not the spec's).
"""

from __future__ import annotations

import pytest
import schemathesis
from app_support import API_KEY
from hypothesis import HealthCheck, settings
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


# The spec does not depend on the models or the database, so it is read from an app that is
# never started. (``schemathesis.pytest.from_fixture`` fails on pytest 9: it reads a private
# attribute of the test node.)
schema = schemathesis.openapi.from_dict(
    create_app(Settings(models_dir="unused", database_url="sqlite://")).openapi()
)


@pytest.fixture(scope="module")
def service_app(models_dir, tmp_path_factory):
    """The app the cases are sent to; schemathesis runs its lifespan (until the process ends)."""
    database = tmp_path_factory.mktemp("schemathesis") / "service.sqlite"
    return create_app(
        Settings(models_dir=models_dir, database_url=f"sqlite:///{database}", api_key=API_KEY)
    )


@schema.parametrize()
@settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    database=None,
)
def test_no_server_error_and_only_documented_statuses(case, service_app):
    case.call_and_validate(app=service_app, checks=CHECKS)


@schema.parametrize()
@settings(
    max_examples=8,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    database=None,
)
def test_the_same_with_the_api_key(case, service_app):
    case.call_and_validate(app=service_app, checks=CHECKS, headers={"X-API-Key": API_KEY})
