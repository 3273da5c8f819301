"""The page routes through TestClient: HTML and static files served, nothing loaded from
elsewhere, the history and models views showing what the service holds."""

from __future__ import annotations

import json
import re
import sqlite3
from pathlib import Path

import pytest
from web_support import DEFAULT_N

from app.api.routes.pages import BROKEN_COLOUR, life_colour

STATIC = Path(__file__).resolve().parents[2] / "app" / "static"
# src=, href=, url(), import ... from and fetch() targets that leave this service.
EXTERNAL = re.compile(
    r"""(?:src|href|action)\s*=\s*["']\s*(?:https?:)?//|url\(\s*["']?\s*(?:https?:)?//|"""
    r"""\bfrom\s+["'](?:https?:)?//|\bimport\s*\(\s*["'](?:https?:)?//|fetch\(\s*["'](?:https?:)?//""",
    re.IGNORECASE,
)


def _life(**changes: float) -> list[float]:
    life = [1.0] * DEFAULT_N
    for key, value in changes.items():
        life[int(key.lstrip("c"))] = value
    return life


def _recommend(client, tbm_id: str | None, stroke: int | None, **changes: float) -> dict:
    body: dict = {"cutter_life": _life(**changes)}
    if tbm_id is not None:
        body["tbm_id"] = tbm_id
    if stroke is not None:
        body["stroke"] = stroke
    response = client.post("/recommend", json=body)
    assert response.status_code == 200, response.text
    return response.json()


def test_advisor_page_lists_models_and_loads_its_modules(page_client):
    response = page_client.get("/")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    html = response.text
    assert '<option value="fixed" selected>' in html
    assert '<option value="idle" >' in html or '<option value="idle">' in html
    assert 'type="module" src="/static/js/advisor.js"' in html
    assert 'id="api-key"' not in html  # no key asked for when the service has none
    page_data = re.search(r'<script type="application/json" id="page-data">(.*?)</script>', html)
    assert page_data is not None
    assert '"n_cutters": 41' in page_data.group(1)
    assert '"api_key_required": false' in page_data.group(1)
    models = {m["id"]: m for m in json.loads(page_data.group(1))["models"]}
    # The held-out comparison of each model, not its whole manifest.
    assert "manifest" not in models["fixed"]
    assert models["fixed"]["evaluation"] == {
        "episodes": 3, "strokes_per_episode": 1000, "model_mean": 901.25,
        "rule": "rule-threshold", "rule_mean": 870.5, "mean": 30.75,
        "ci95_low": 20.5, "ci95_high": 41.0,
    }
    assert models["idle"]["evaluation"] is None


def test_advisor_page_asks_for_the_key_when_the_service_has_one(make_page_client):
    client = make_page_client(api_key="page-key")
    html = client.get("/").text
    assert 'id="api-key"' in html
    assert '"api_key_required": true' in html
    assert "page-key" not in html  # the key itself never reaches the page


@pytest.mark.parametrize(
    ("path", "media"),
    [
        ("/static/css/app.css", "text/css"),
        ("/static/js/advisor.js", "javascript"),
        ("/static/js/api.js", "javascript"),
        ("/static/js/cutterhead.js", "javascript"),
        ("/static/favicon.svg", "image/svg+xml"),
    ],
)
def test_static_files_are_served(page_client, path, media):
    response = page_client.get(path)
    assert response.status_code == 200
    assert media in response.headers["content-type"]
    assert response.content == (STATIC / path.removeprefix("/static/")).read_bytes()


def test_static_files_outside_the_folder_are_not_served(page_client):
    # Encoded so that the client sends the dots instead of normalising them away.
    assert page_client.get("/static/%2e%2e/main.py").status_code == 404
    assert page_client.get("/static/..%2fmain.py").status_code == 404
    assert page_client.get("/static/js/missing.js").status_code == 404


def test_external_url_pattern_catches_what_it_must():
    # Guards the test below against a pattern that matches nothing.
    for bad in ('<script src="https://cdn.example/htmx.js">', "<link href='//cdn.example/a.css'>",
                "import x from 'https://esm.sh/lib'", "background: url(http://x/y.png)"):
        assert EXTERNAL.search(bad), bad
    assert not EXTERNAL.search('<script type="module" src="/static/js/advisor.js">')


def test_no_page_or_static_file_loads_anything_from_elsewhere(page_client):
    _recommend(page_client, "TBM-X", 1, c3=0.0)
    for path in ("/", "/ui/history", "/ui/models"):
        html = page_client.get(path).text
        assert not EXTERNAL.search(html), path
    for file in STATIC.rglob("*"):
        if file.is_file() and file.suffix in (".js", ".css", ".svg", ".html"):
            text = file.read_text(encoding="utf-8")
            # The SVG namespace is an identifier, not something fetched.
            text = text.replace("http://www.w3.org/2000/svg", "")
            assert not EXTERNAL.search(text), file
            assert "http://" not in text and "https://" not in text, file


def test_history_endpoints(page_client):
    assert page_client.get("/history/tbms").json() == []
    missing = page_client.get("/history/latest", params={"tbm_id": "TBM-9"})
    assert missing.status_code == 404
    assert "TBM-9" in missing.json()["detail"]
    first = _recommend(page_client, "TBM-1", 10, c5=0.2)
    second = _recommend(page_client, "TBM-1", 11, c5=0.1, c7=0.0)
    _recommend(page_client, "TBM-2", 3)
    _recommend(page_client, None, None)
    feedback = page_client.post(
        "/feedback",
        json={"recommendation_id": first["recommendation_id"], "decision": "rejected",
              "comment": "no access to the head this shift"},
    )
    assert feedback.status_code == 201

    machines = page_client.get("/history/tbms").json()
    assert [m["tbm_id"] for m in machines] == ["TBM-2", "TBM-1"]
    assert machines[1]["recommendations"] == 2
    assert machines[1]["last_stroke"] == 11

    latest = page_client.get("/history/latest", params={"tbm_id": "TBM-1"}).json()
    assert latest["recommendation_id"] == second["recommendation_id"]
    assert latest["cutter_life"][7] == 0.0
    assert latest["replace"] == [40]
    assert {(m["from"], m["to"]) for m in latest["move"]} == {(30, 12), (22, 5)}
    assert latest["baseline"]["estimated_reward"] == second["baseline"]["estimated_reward"]

    recent = page_client.get("/history/recommendations", params={"tbm_id": "TBM-1"}).json()
    assert [r["stroke"] for r in recent] == [11, 10]
    assert recent[0]["feedback"] == []
    assert recent[1]["feedback"][0]["decision"] == "rejected"
    assert recent[1]["feedback"][0]["comment"] == "no access to the head this shift"
    assert len(page_client.get("/history/recommendations").json()) == 4

    series = page_client.get("/history/life", params={"tbm_id": "TBM-1"}).json()
    assert series["n_cutters"] == DEFAULT_N
    assert [p["stroke"] for p in series["points"]] == [10, 11]
    assert [p["cutter_life"][5] for p in series["points"]] == [0.2, 0.1]
    assert page_client.get("/history/life", params={"tbm_id": "nope"}).status_code == 404
    assert page_client.get("/history/life", params={"tbm_id": ""}).status_code == 422


def test_history_page_shows_recommendations_feedback_and_the_life_chart(page_client):
    assert "No machine has sent a state" in page_client.get("/ui/history").text
    recs = [_recommend(page_client, "TBM-1", s, c5=1 - 0.1 * s, c7=0.0) for s in range(4)]
    _recommend(page_client, "TBM-2", 1)
    page_client.post(
        "/feedback",
        json={"recommendation_id": recs[2]["recommendation_id"], "decision": "modified",
              "performed": {"replace": [7], "move": []}, "operator": "Kari",
              "comment": "only the broken one"},
    )
    html = page_client.get("/ui/history", params={"tbm_id": "TBM-1"}).text
    chart = re.search(r'<svg id="life-chart".*?</svg>', html, re.S)
    assert chart is not None
    cells = re.findall(r'<rect [^>]*fill="([^"]+)"><title>([^<]+)</title>', chart.group(0))
    assert len(cells) == 4 * DEFAULT_N
    titles = dict((title, fill) for fill, title in cells)
    assert titles["stroke 3, cutter 5: life 0.70"] == life_colour(0.7)
    assert titles["stroke 0, cutter 7: life 0.00"] == BROKEN_COLOUR
    for rec in recs:
        assert f'data-recommendation="{rec["recommendation_id"]}"' in html
    assert "TBM TBM-2" in html
    assert '<span class="tag modified">modified</span>' in html
    assert "by Kari" in html and "only the broken one" in html
    assert "did: replace 7" in html
    assert re.search(r"replace 40; move (22&rarr;5, 30&rarr;12|30&rarr;12, 22&rarr;5)<", html)
    # The other machine's chart is one click away.
    other = page_client.get("/ui/history", params={"tbm_id": "TBM-2"}).text
    assert len(re.findall(r"<rect ", other)) == DEFAULT_N


def test_history_page_shows_a_correction_and_what_it_superseded(page_client):
    rec = _recommend(page_client, "TBM-C", 1, c7=0.0)["recommendation_id"]
    first = page_client.post("/feedback", json={"recommendation_id": rec, "decision": "rejected"})
    fix = page_client.post("/feedback", json={"recommendation_id": rec, "decision": "accepted",
                                              "corrects": first.json()["id"]})
    assert fix.status_code == 201, fix.text
    html = page_client.get("/ui/history", params={"tbm_id": "TBM-C"}).text
    assert html.count("(superseded)") == 1
    assert f"corrects #{first.json()['id']}" in html
    assert html.index('<span class="tag rejected">') < html.index("(superseded)")
    assert html.index("(superseded)") < html.index('<span class="tag accepted">')
    latest = page_client.get("/history/latest", params={"tbm_id": "TBM-C"}).json()
    assert [(f["decision"], f["corrects"]) for f in latest["feedback"]] == [
        ("rejected", None), ("accepted", first.json()["id"])
    ]


def test_history_page_escapes_what_operators_typed(page_client):
    rec = _recommend(page_client, "<b>TBM</b>", 1)
    page_client.post(
        "/feedback",
        json={"recommendation_id": rec["recommendation_id"], "decision": "accepted",
              "comment": "<script>alert(1)</script>"},
    )
    html = page_client.get("/ui/history").text
    assert "<script>alert(1)</script>" not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "<b>TBM</b>" not in html


def test_models_page_shows_active_model_and_manifest_evaluation(page_client):
    html = page_client.get("/ui/models").text
    row = re.search(r'<tr data-model="fixed">.*?</tr>', html, re.S).group(0)
    assert '<span class="tag active">active</span>' in row
    assert "812.5" in row  # validation mean reward
    assert "901.2" in row  # held-out mean reward
    assert "rule-threshold (870.5)" in row
    assert "+30.75 [20.50, 41.00]" in row
    idle = re.search(r'<tr data-model="idle">.*?</tr>', html, re.S).group(0)
    assert "active" not in idle
    assert "not evaluated" in idle
    assert "Model minus rule-threshold, paired over the same seeds: <strong>+30.75</strong>" in html
    assert "seeds 3000000..3000002 (3 episodes of 1000 strokes)" in html


def test_models_page_names_the_rule_and_the_critic_a_model_observes(tmp_path):
    from service_fixtures import app_clients

    from tbmsim.checkpoint import load_checkpoint

    shipped = Path(__file__).resolve().parents[2] / "models"
    manifest = load_checkpoint(shipped / "critic-plan-0").manifest
    with app_clients(shipped, f"sqlite:///{tmp_path / 'models-page.db'}") as start:
        html = start().get("/ui/models").text
    detail = re.search(r'<section class="card model-detail" id="model-critic-plan-0">.*?</section>',
                       html, re.S).group(0)
    assert "rule_plan, strokes_left, critic_plan" in detail
    rule = "urgency(horizon=50.0, urgency=4.0, span_bonus=25.0)"
    assert f"<dt>Feature rule</dt><dd>{rule}</dd>" in detail
    assert (
        f"<dt>Candidate critic</dt><dd>8 candidate families, margin 0.01, reads cutter_life, "
        f"rule_plan, strokes_left (critic.pt, sha256 {manifest.feature_critic.weights_sha256[:12]})"
    ) in detail
    plain = re.search(
        r'<section class="card model-detail" id="model-td3-cpu-default">.*?</section>', html, re.S
    ).group(0)
    assert "Feature rule" not in plain and "Candidate critic" not in plain


def test_models_page_reports_a_broken_checkpoint(make_page_client, web_models, tmp_path):
    import shutil

    root = tmp_path / "models"
    shutil.copytree(web_models / "fixed", root / "fixed")
    (root / "broken").mkdir()
    (root / "broken" / "manifest.json").write_text("{not json", encoding="utf-8")
    client = make_page_client(models_dir=root)
    html = client.get("/ui/models").text
    assert "Checkpoint <strong>broken</strong> was not loaded" in html
    assert '<tr data-model="fixed">' in html


def test_feedback_from_the_page_is_stored_where_history_reads_it(page_client, tmp_path):
    # The browser tests look rows up in the file directly; this holds the table names to it.
    rec = _recommend(page_client, "TBM-1", 5)
    page_client.post("/feedback", json={"recommendation_id": rec["recommendation_id"],
                                        "decision": "accepted"})
    with sqlite3.connect(tmp_path / "web.sqlite") as db:
        rows = db.execute("SELECT decision FROM feedback WHERE recommendation_id = ?",
                          (rec["recommendation_id"],)).fetchall()
    assert rows == [("accepted",)]


def test_pages_render_without_any_model(make_page_client, tmp_path):
    empty = tmp_path / "no-models"
    empty.mkdir()
    client = make_page_client(models_dir=empty)
    advisor = client.get("/")
    assert advisor.status_code == 200
    assert "No model is loaded: the service cannot recommend" in advisor.text
    models = client.get("/ui/models")
    assert models.status_code == 200
    assert "No model is loaded." in models.text
    assert client.get("/ui/history").status_code == 200


def test_history_page_charts_one_position_over_the_strokes(page_client):
    for stroke, value in enumerate((0.9, 0.6, 0.0)):
        _recommend(page_client, "TBM-1", stroke, c12=value)
    html = page_client.get("/ui/history", params={"tbm_id": "TBM-1", "position": 12}).text
    chart = re.search(r'<svg id="position-chart".*?</svg>', html, re.S).group(0)
    assert 'data-position="12"' in chart
    titles = re.findall(r"<title>([^<]+)</title>", chart)
    assert titles == ["stroke 0: life 0.90", "stroke 1: life 0.60", "stroke 2: life 0.00"]
    ys = [float(y) for y in re.findall(r'<circle cx="[^"]+" cy="([^"]+)"', chart)]
    assert ys[0] < ys[1] < ys[2]  # lower life drawn lower
    assert '<option value="12" selected>' in html
    # Without a position: the outermost cutter; an out-of-range one falls back to it too.
    default = page_client.get("/ui/history", params={"tbm_id": "TBM-1"}).text
    assert f'data-position="{DEFAULT_N - 1}"' in default
    beyond = page_client.get("/ui/history", params={"tbm_id": "TBM-1", "position": 500}).text
    assert f'data-position="{DEFAULT_N - 1}"' in beyond
    for bad in ("-1", "x", "1e3"):
        page = page_client.get("/ui/history", params={"tbm_id": "TBM-1", "position": bad})
        assert page.status_code == 200
        assert f'data-position="{DEFAULT_N - 1}"' in page.text
