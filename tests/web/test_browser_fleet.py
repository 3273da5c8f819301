"""The operator page for a fleet of machines (issue 14), in Debian's headless Chromium against a
real uvicorn with ``TBM_FLEET``: the TBM id picks the machine's own model, any head is drawn
with a ring at each track, and the plan's stop is shown in the site's units."""

from __future__ import annotations

import httpx
import pytest
import yaml
from web_support import BIG_HEAD, DEFAULT_N, build_fleet_models, serve

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def live(chromium, tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("fleet")
    models = build_fleet_models(root / "models")
    fleet = root / "fleet.yaml"
    fleet.write_text(yaml.safe_dump({"TBM-G": "head-62"}), encoding="utf-8")
    with serve(models, f"sqlite:///{root / 'fleet.sqlite'}", fleet=str(fleet)) as base:
        yield base


def test_the_tbm_id_picks_its_model_and_any_head_is_drawn(page, live: str):
    page.goto(f"{live}/")
    page.wait_for_selector("body[data-ready='true']")
    assert page.input_value("#model") == "fixed"
    page.fill("#tbm-id", "TBM-G")
    assert page.input_value("#model") == "head-62"
    assert page.inner_text("#fleet-note") == "TBM TBM-G is served by model head-62 (TBM_FLEET)."
    n = BIG_HEAD.n_cutters
    page.click("#fill-new-btn")
    page.click("#recommend-btn")
    page.wait_for_selector("#result:not([hidden])")
    assert "head-62" in page.inner_text("#rec-meta")
    assert page.locator("#cutterhead g.cutter").count() == n == 62
    # One ring per track: the 12.3 m head's 62 cutters sit on 62 distinct radii.
    assert page.locator("#cutterhead circle.track").count() == n
    assert page.locator(f'g.cutter[data-index="{n - 1}"] .replace-ring').count() == 1
    # The test site gives no minutes: the stop is counted in cutters only.
    assert page.inner_text("#downtime") == "1 cutters / 0 cutters"
    assert page.is_hidden("#values-row")

    # A machine the fleet does not map keeps the model chosen on the page.
    page.fill("#tbm-id", "TBM-OTHER")
    assert page.is_hidden("#fleet-note")
    page.select_option("#model", "fixed")
    page.click("#fill-new-btn")
    page.click("#recommend-btn")
    page.wait_for_function(
        f"() => document.querySelectorAll('#cutterhead g.cutter').length === {DEFAULT_N}"
    )


def test_the_fleet_file_is_on_the_page(live: str):
    html = httpx.get(f"{live}/", timeout=10).text
    assert '"fleet": {"TBM-G": "head-62"}' in html
