"""Property-based tests against the served OpenAPI spec with every schemathesis check
(``schemathesis_support.CHECKS``): no 500, only documented statuses, responses that match their
schema, content type and headers, schema-valid requests accepted and schema-violating ones
refused, the key enforced where the spec declares it, and a correct ``Allow`` on 405.

The spec is read from the started app (``from_asgi`` runs its lifespan), so it holds the cutter
counts of the loaded models (5 and 41 here). The only exceptions are those of
``schemathesis.toml`` (plan rules that the 422 responses document, the 409s of issue 15). The
command line with all phases against a real server is
tests/reliability/test_stateful_schemathesis.py.
"""

from __future__ import annotations

import pytest
import schemathesis
from app_support import API_KEY
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis_support import CHECKS, config

from app.core.config import Settings
from app.main import create_app


def _app(models_dir, folder, api_key):
    return create_app(
        Settings(
            models_dir=models_dir,
            database_url=f"sqlite:///{folder / 'service.sqlite'}",
            api_key=api_key,
            log_level="WARNING",
        )
    )


@pytest.fixture(scope="module")
def keyed_app(models_dir, tmp_path_factory):
    """The app the cases are sent to; schemathesis runs its lifespan (until the process ends)."""
    return _app(models_dir, tmp_path_factory.mktemp("schemathesis-keyed"), API_KEY)


@pytest.fixture(scope="module")
def open_app(models_dir, tmp_path_factory):
    return _app(models_dir, tmp_path_factory.mktemp("schemathesis-open"), None)


@pytest.fixture(scope="module")
def keyed_schema(keyed_app):
    return schemathesis.openapi.from_asgi("/openapi.json", keyed_app, config=config())


@pytest.fixture(scope="module")
def open_schema(open_app):
    return schemathesis.openapi.from_asgi("/openapi.json", open_app, config=config())


# The operations, from a spec read without starting an app (only the paths are needed here;
# ``schemathesis.pytest.from_fixture`` would read the started one's, but fails on pytest 9: it
# reads a private attribute of the test node). Each test then takes the operation from the
# started app's spec, which holds the cutter counts.
SPEC = create_app(Settings(models_dir="unused", database_url="sqlite://")).openapi()
OPERATIONS = [(path, method.upper()) for path, item in SPEC["paths"].items() for method in item]
IDS = [f"{method} {path}" for path, method in OPERATIONS]
# Negative cases too where there is something to make invalid (parameters or a body).
CASES = [
    pytest.param(path, method, mode, id=f"{method} {path} {mode.value}")
    for path, method in OPERATIONS
    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)
    if mode == GenerationMode.POSITIVE
    or SPEC["paths"][path][method.lower()].get("parameters")
    or SPEC["paths"][path][method.lower()].get("requestBody")
]


def _run(schema, path, method, mode, app, headers, max_examples):
    operation = schema[path][method]

    # The key goes into the generation, so that a negative case never counts "no key" as the
    # schema violation it tests while the key is then sent anyway.
    @given(case=operation.as_strategy(generation_mode=mode, headers=headers))
    @settings(
        max_examples=max_examples,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        database=None,
    )
    def check(case):
        case.call_and_validate(app=app, checks=CHECKS)

    check()


@pytest.mark.parametrize(("path", "method", "mode"), CASES)
def test_with_the_key_every_check_passes(keyed_schema, keyed_app, path, method, mode):
    _run(keyed_schema, path, method, mode, keyed_app, {"X-API-Key": API_KEY}, 10)


@pytest.mark.parametrize(("path", "method"), OPERATIONS, ids=IDS)
def test_without_the_key_every_check_passes(keyed_schema, keyed_app, path, method):
    # Keyed operations answer 401 (documented), the others as with the key.
    _run(keyed_schema, path, method, GenerationMode.POSITIVE, keyed_app, None, 4)


@pytest.mark.parametrize(("path", "method", "mode"), CASES)
def test_an_open_service_declares_no_key_and_every_check_passes(
    open_schema, open_app, path, method, mode
):
    _run(open_schema, path, method, mode, open_app, None, 5)
