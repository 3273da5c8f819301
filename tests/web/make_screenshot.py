"""Screenshots of the operator page for docs/: ``python tests/web/make_screenshot.py``.

Serves the app (uvicorn on loopback, a temporary database, the tiny test models of
web_support) and feeds it 60 simulated strokes of one machine: the state each stroke comes from
``tbmsim``'s environment, the operator follows the rule-based plan and says so through
``POST /feedback``. Then headless Chromium types in the last state, asks for a recommendation
and saves the views:

- ``docs/screenshot.png``: the advisor with the recommendation drawn (laptop, 1280 px);
- ``docs/screenshot-tablet.png``: the same on a tablet (768 px, touch), one cutter picked;
- ``docs/screenshot-history.png``, ``docs/screenshot-models.png``: the other two views.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))  # service_fixtures

from web_support import CHROMIUM, CHROMIUM_ARGS, REPO, build_models, serve  # noqa: E402

from tbmsim.actions import Move, Plan, encode  # noqa: E402
from tbmsim.config import SiteConfig  # noqa: E402
from tbmsim.env import CutterChangingEnv  # noqa: E402

TBM = "TBM-1"
STROKES = 60


def feed_history(base: str, seed: int) -> tuple[int, list[float], list[int]]:
    """Simulated strokes of one machine through the API, at least ``STROKES`` and then on to
    the first state with a broken cutter (so the picture shows one); returns the stroke
    number, the state and the cutters blocky rock broke in that stroke."""
    env = CutterChangingEnv(SiteConfig())
    state, _ = env.reset(seed=seed)
    blocky: list[int] = []
    stroke = 0
    with httpx.Client(base_url=base, timeout=30) as client:
        while stroke < STROKES or (np.all(state > 0) and stroke < 4 * STROKES):
            rec = client.post(
                "/recommend",
                json={"cutter_life": [float(v) for v in state], "tbm_id": TBM,
                      "stroke": stroke, "blocky_broken": blocky},
            ).raise_for_status().json()
            rule = rec["baseline"]
            plan = Plan(tuple(rule["replace"]),
                        tuple(Move(m["from"], m["to"]) for m in rule["move"]))
            if stroke % 10 == 9:
                body = {"decision": "modified", "performed": {"replace": rule["replace"],
                                                              "move": rule["move"]},
                        "operator": "shift A", "comment": "followed the rule's plan"}
                client.post("/feedback", json={"recommendation_id": rec["recommendation_id"],
                                               **body}).raise_for_status()
            state, _, _, _, info = env.step(encode(plan, env.n_cutters))
            blocky = [int(i) for i in info["blocky_broken"]]
            stroke += 1
    return stroke, [round(float(v), 3) for v in state], blocky


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    if not CHROMIUM.exists():
        sys.exit(f"{CHROMIUM} is missing (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        models = build_models(Path(tmp) / "models")
        with serve(models, f"sqlite:///{Path(tmp) / 'shots.sqlite'}") as base:
            stroke, life, blocky = feed_history(base, args.seed)
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
                try:
                    for name, options in (
                        ("screenshot.png", {"viewport": {"width": 1280, "height": 900}}),
                        ("screenshot-tablet.png", {"viewport": {"width": 768, "height": 1024},
                                                   "has_touch": True, "is_mobile": True}),
                    ):
                        page = browser.new_context(**options).new_page()
                        page.goto(f"{base}/")
                        page.wait_for_selector("body[data-ready='true']")
                        page.fill("#cutter-life", ", ".join(str(v) for v in life))
                        page.fill("#tbm-id", TBM)
                        page.fill("#stroke", str(stroke))
                        page.fill("#blocky-broken", ", ".join(str(i) for i in blocky))
                        page.click("#recommend-btn")
                        page.wait_for_selector("#result:not([hidden])")
                        page.wait_for_function(
                            "document.querySelector('#reward-whatif').textContent !== '...'"
                        )
                        if "tablet" in name:
                            page.tap('g.cutter[data-index="33"]')
                        page.screenshot(path=str(args.out / name), full_page=True)
                        page.context.close()
                    page = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()
                    page.goto(f"{base}/ui/history?tbm_id={TBM}")
                    page.screenshot(path=str(args.out / "screenshot-history.png"))
                    page.goto(f"{base}/ui/models")
                    page.screenshot(path=str(args.out / "screenshot-models.png"), full_page=True)
                finally:
                    browser.close()
    print(f"screenshots written to {args.out}")


if __name__ == "__main__":
    main()
