"""Fixtures of the operator page's tests: a tiny models folder (see web_support), an app on a
fresh SQLite file per test for TestClient, and a real uvicorn plus headless Chromium for the
end-to-end tests (skipped, with the reason, when Chromium or playwright is missing)."""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient
from service_fixtures import app_clients
from web_support import CHROMIUM, CHROMIUM_ARGS, build_models

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def web_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_models(tmp_path_factory.mktemp("web-models"))


@pytest.fixture
def make_page_client(web_models: Path, tmp_path: Path) -> Iterator:
    with app_clients(web_models, f"sqlite:///{tmp_path / 'web.sqlite'}") as start:
        yield start


@pytest.fixture
def page_client(make_page_client) -> TestClient:
    return make_page_client()


@pytest.fixture(scope="module")
def chromium():
    """A headless Chromium (Debian's) driven by playwright; one per test module."""
    if importlib.util.find_spec("playwright") is None:
        pytest.skip("the playwright Python package is not installed (pip install playwright)")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def page(chromium, live):
    """A fresh browser tab on the module's ``live`` server; the test fails on any page error."""
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda err: errors.append(str(err)))
    page.set_default_timeout(15_000)
    yield page
    context.close()
    assert errors == [], errors
