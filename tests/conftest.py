"""Suite-wide rules. Under CI (CI=true) a test that needs PostgreSQL or Chromium must run:
a skip of a test marked ``postgres`` or ``browser`` is turned into a failure there."""

from __future__ import annotations

import os

import pytest

IN_CI = os.environ.get("CI", "").lower() == "true"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if (
        IN_CI
        and report.skipped
        and (item.get_closest_marker("postgres") or item.get_closest_marker("browser"))
    ):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.longrepr = f"skipped under CI=true, where it must run: {reason}"
