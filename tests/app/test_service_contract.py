"""The served OpenAPI spec states what the service enforces (issue 20), rule by rule: the
cutter counts of the loaded models, patterns for ids and names, RFC 3339 times, JSON numbers,
the decision/plan pairing, the 422s of the rules JSON Schema cannot state, links, and 405s
with a complete ``Allow``. Each rule is checked in the spec and in what the service answers."""

from __future__ import annotations

import re
import shutil

import jsonschema_rs
import pytest
from app_support import DEFAULT_N, SMALL_N, full_life

UUID = "c0273a0c-e7b8-4551-bfa5-bae9fa17d21f"
SMALL = ["small-crowded", "small-history", "small-idle", "small-replace",
         "small-replace-better", "small-replace-worse"]


def _spec(client) -> dict:
    return client.get("/openapi.json").json()


def _body_schema(spec: dict, name: str) -> dict:
    """The component with its $refs inlined, for jsonschema."""
    components = spec["components"]["schemas"]

    def inline(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return inline(components[node["$ref"].rsplit("/", 1)[1]])
            return {k: inline(v) for k, v in node.items()}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    return inline(components[name])


def _valid(schema: dict, body: dict) -> bool:
    # schemathesis's own validator (a dependency of it), JSON Schema 2020-12 as OpenAPI 3.1.
    return jsonschema_rs.Draft202012Validator(schema).is_valid(body)


def test_the_cutter_counts_of_the_loaded_models_are_in_the_schema(client):
    spec = _spec(client)
    request = spec["components"]["schemas"]["RecommendRequest"]
    by_count = {
        branch["properties"]["cutter_life"]["minItems"]: branch
        for branch in request["anyOf"]
        if "model" in branch.get("required", [])
    }
    assert sorted(by_count) == [SMALL_N, DEFAULT_N]
    assert by_count[SMALL_N]["properties"]["model"]["enum"] == SMALL
    assert by_count[DEFAULT_N]["properties"]["model"]["enum"] == ["idle", "tiny-td3"]
    assert f"{SMALL_N} (small-crowded" in request["description"]
    schema = _body_schema(spec, "RecommendRequest")
    # What the schema accepts, the service answers; what it refuses, the service refuses.
    for body, ok in (
        ({"cutter_life": full_life()}, True),  # the active model's 41
        ({"cutter_life": full_life(SMALL_N)}, False),
        ({"cutter_life": full_life(SMALL_N), "model": "small-idle"}, True),
        ({"cutter_life": full_life(), "model": "small-idle"}, False),
        ({"cutter_life": full_life(), "blocky_broken": [DEFAULT_N - 1]}, True),
        ({"cutter_life": full_life(), "blocky_broken": [DEFAULT_N]}, False),
        ({"cutter_life": full_life(SMALL_N), "model": "nope"}, False),
    ):
        assert _valid(schema, body) is ok, body
        status = client.post("/recommend", json=body).status_code
        assert (status == 200) is ok, (body, status)


def test_evaluate_states_the_counts_for_plans_and_documents_the_rest(client):
    spec = _spec(client)
    schema = _body_schema(spec, "EvaluateRequest")
    assert _valid(schema, {"cutter_life": full_life(), "replace": [40]})
    assert not _valid(schema, {"cutter_life": full_life(), "replace": [41]})
    assert not _valid(schema, {"cutter_life": full_life(), "replace": [3, 3]})
    small = {"cutter_life": full_life(SMALL_N), "model": "small-idle"}
    assert not _valid(schema, {**small, "move": [{"from": 5, "to": 1}]})
    # An outward move is schema-valid (no JSON Schema compares two fields): a documented 422.
    outward = {**small, "move": [{"from": 1, "to": 3}]}
    assert _valid(schema, outward)
    reply = client.post("/evaluate", json=outward)
    assert reply.status_code == 422 and reply.json()["detail"][0]["type"] == "plan_rule"
    documented = spec["paths"]["/evaluate"]["post"]["responses"]["422"]
    assert "go inward" in documented["description"]
    examples = documented["content"]["application/json"]["examples"]
    assert {"length_mismatch", "outward_move", "moved_twice", "replaced_and_moved"} <= set(
        examples
    )
    assert examples["outward_move"]["value"]["detail"][0]["type"] == "plan_rule"
    assert "examples" in spec["paths"]["/recommend"]["post"]["responses"]["422"]["content"][
        "application/json"
    ]


def test_the_schema_follows_a_reload(make_client, models_dir, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    shutil.copytree(models_dir / "tiny-td3", models / "tiny-td3")
    client = make_client(models_dir=models)
    counts = [b["properties"]["cutter_life"]["minItems"]
              for b in _spec(client)["components"]["schemas"]["RecommendRequest"]["anyOf"]]
    assert set(counts) == {DEFAULT_N}
    shutil.copytree(models_dir / "small-idle", models / "small-idle")
    assert client.post("/models/reload").status_code == 200
    counts = [b["properties"]["cutter_life"]["minItems"]
              for b in _spec(client)["components"]["schemas"]["RecommendRequest"]["anyOf"]]
    assert set(counts) == {DEFAULT_N, SMALL_N}


def test_a_fleet_machine_gets_its_models_count(make_client, tmp_path):
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text("TBM-SMALL: small-idle\n", encoding="utf-8")
    client = make_client(fleet=fleet)
    schema = _body_schema(_spec(client), "RecommendRequest")
    small = {"cutter_life": full_life(SMALL_N), "tbm_id": "TBM-SMALL"}
    assert _valid(schema, small) and client.post("/recommend", json=small).status_code == 200
    wrong = {"cutter_life": full_life(), "tbm_id": "TBM-SMALL"}
    assert not _valid(schema, wrong)
    assert client.post("/recommend", json=wrong).status_code == 422
    other = {"cutter_life": full_life(), "tbm_id": "TBM-OTHER"}
    assert _valid(schema, other) and client.post("/recommend", json=other).status_code == 200


@pytest.mark.parametrize(
    ("value", "ok"),
    [
        ("2026-12-12T10:00:00Z", True),
        ("2026-12-12T10:00:00.123456+05:30", True),
        ("2026-12-12t10:00:00z", True),  # RFC 3339 lets T and Z be lower case
        ("0.5", False),  # was taken as a Unix time
        ("1765533600", False),
        ("2026-12-12", False),
        ("2026-12-12T10:00:00", False),  # no zone
        ("2026-12-12 10:00:00Z", False),
        ("2026-02-30T10:00:00Z", False),
        ("2026-12-12T24:00:00Z", False),
    ],
)
@pytest.mark.parametrize("path", ["/feedback", "/feedback/export"])
@pytest.mark.parametrize("name", ["since", "until"])
def test_times_are_rfc3339_date_times_with_a_zone(client, path, name, value, ok):
    reply = client.get(path, params={name: value})
    assert (reply.status_code == 200) is ok, reply.text
    if not ok:
        assert reply.status_code == 422
        assert "RFC 3339" in reply.json()["message"]
    parameter = next(
        p for p in _spec(client)["paths"][path]["get"]["parameters"] if p["name"] == name
    )
    assert {"type": "string", "format": "date-time"} in parameter["schema"]["anyOf"]


def test_ids_names_and_text_refuse_nul_and_the_schema_says_so(client):
    spec = _spec(client)
    pattern = spec["components"]["schemas"]["RecommendRequest"]["properties"]["tbm_id"]["anyOf"][
        0
    ]["pattern"]
    assert re.fullmatch(pattern, "TBM 7 / Süd\tline\n") and not re.search(pattern, "a\x00")
    for name in ("operator", "comment"):
        field = spec["components"]["schemas"]["FeedbackCreate"]["properties"][name]
        assert field["anyOf"][0]["pattern"] == pattern
    for path in ("/feedback", "/feedback/export", "/history/latest", "/history/recommendations"):
        parameter = next(
            p for p in spec["paths"][path]["get"]["parameters"] if p["name"] == "tbm_id"
        )
        patterns = [branch.get("pattern") for branch in parameter["schema"].get("anyOf", [])]
        assert pattern in patterns + [parameter["schema"].get("pattern")], path
    rec = client.post("/recommend", json={"cutter_life": full_life(), "tbm_id": "T1"}).json()
    body = {"recommendation_id": rec["recommendation_id"], "decision": "accepted"}
    for name in ("operator", "comment"):
        reply = client.post("/feedback", json={**body, name: "a\x00b"})
        assert reply.status_code == 422
        assert reply.json()["message"] == f"{name}: must not contain the NUL character (U+0000)"
    reply = client.post("/recommend", json={"cutter_life": full_life(), "tbm_id": "a\x00"})
    assert reply.status_code == 422 and "NUL" in reply.json()["message"]
    for path in ("/feedback", "/history/latest"):
        assert client.get(path, params={"tbm_id": "a\x00"}).status_code == 422, path
    # Other control characters are text like any other, stored as sent.
    odd = "line\nbreak\tand \x1f unit separator"
    assert client.post("/recommend", json={"cutter_life": full_life(), "tbm_id": odd}).json()[
        "tbm_id"
    ] == odd
    ok = client.post("/feedback", json={**body, "operator": odd, "comment": odd})
    assert ok.status_code == 201 and ok.json()["operator"] == odd


def test_a_recommendation_id_is_a_uuid(client):
    spec = _spec(client)
    field = spec["components"]["schemas"]["FeedbackCreate"]["properties"]["recommendation_id"]
    assert field["format"] == "uuid"
    rec = client.post("/recommend", json={"cutter_life": full_life()}).json()["recommendation_id"]
    for bad in ("x", "0" * 36, rec.replace("-", ""), "{" + rec + "}"):
        reply = client.post("/feedback", json={"recommendation_id": bad, "decision": "accepted"})
        assert reply.status_code == 422, bad
        assert "must be a UUID" in reply.json()["message"]
    body = {"recommendation_id": rec.upper(), "decision": "accepted"}
    upper = client.post("/feedback", json=body)
    assert upper.status_code == 201 and upper.json()["recommendation_id"] == rec


@pytest.mark.parametrize(
    "body",
    [
        {"cutter_life": [True] + [1.0] * (DEFAULT_N - 1)},
        {"cutter_life": ["0.5"] + [1.0] * (DEFAULT_N - 1)},
        {"cutter_life": full_life(), "stroke": False},
        {"cutter_life": full_life(), "stroke": "12"},
        {"cutter_life": full_life(), "blocky_broken": [False]},
        # Issue 15's numbers follow the same rule.
        {"cutter_life": full_life(), "tbm_id": "N-1", "stroke": 1, "penetration": True},
        {"cutter_life": full_life(), "tbm_id": "N-1", "stroke": 1, "penetration": "5"},
        {"cutter_life": full_life(), "tbm_id": "N-1", "stroke": 1, "thrust": False},
        {"cutter_life": full_life(), "tbm_id": "N-1", "stroke": 1, "thrust": "12000"},
    ],
)
def test_numbers_are_json_numbers(client, body):
    reply = client.post("/recommend", json=body)
    assert reply.status_code == 422
    assert "Input should be a number" in reply.json()["message"]


@pytest.mark.parametrize("corrects", [True, "1"])
def test_corrects_is_a_json_number(client, corrects):
    body = {"recommendation_id": UUID, "decision": "accepted", "corrects": corrects}
    reply = client.post("/feedback", json=body)  # an unknown id, so a valid body is a 404
    assert reply.status_code == 422 and reply.json()["message"].startswith("corrects: ")


def test_the_409s_are_documented_with_their_bodies(client):
    """Issue 15's conflicts are in the spec, and what the service answers fits it."""
    spec = _spec(client)
    for path, name in (("/recommend", "StrokeConflict"), ("/feedback", "DecisionConflict")):
        conflict = spec["paths"][path]["post"]["responses"]["409"]
        schema = conflict["content"]["application/json"]["schema"]
        assert schema == {"$ref": f"#/components/schemas/{name}"}, path
    body = {"cutter_life": full_life(), "tbm_id": "C-1", "stroke": 5}
    first = client.post("/recommend", json=body)
    assert first.status_code == 200
    stroke_conflict = _body_schema(spec, "StrokeConflict")
    for other in ({**body, "stroke": 4}, {**body, "blocky_broken": [1]}):
        reply = client.post("/recommend", json=other)
        assert reply.status_code == 409 and _valid(stroke_conflict, reply.json()), reply.text
    decision = {"recommendation_id": first.json()["recommendation_id"], "decision": "rejected"}
    assert client.post("/feedback", json=decision).status_code == 201
    again = client.post("/feedback", json={**decision, "decision": "accepted"})
    assert again.status_code == 409
    assert _valid(_body_schema(spec, "DecisionConflict"), again.json()), again.text


def test_an_integral_float_is_an_integer_as_in_json_schema(client):
    body = {"cutter_life": full_life(), "stroke": 12.0, "blocky_broken": [3.0]}
    reply = client.post("/recommend", json=body)
    assert reply.status_code == 200 and reply.json()["stroke"] == 12


def test_decision_and_performed_pair_in_the_schema(client):
    schema = _body_schema(_spec(client), "FeedbackCreate")
    plan = {"replace": [1], "move": []}
    for extra, ok in (
        ({"decision": "accepted"}, True),
        ({"decision": "rejected", "performed": None}, True),
        ({"decision": "modified", "performed": plan}, True),
        ({"decision": "modified"}, False),
        ({"decision": "modified", "performed": None}, False),
        ({"decision": "accepted", "performed": plan}, False),
    ):
        body = {"recommendation_id": UUID, **extra}
        assert _valid(schema, body) is ok, extra
        # Unknown id: a valid body gets as far as the lookup (404), an invalid one is a 422.
        assert client.post("/feedback", json=body).status_code == (404 if ok else 422), extra


def test_links_lead_from_a_recommendation_and_from_the_machines(client):
    paths = _spec(client)["paths"]
    ops = {op["operationId"] for item in paths.values() for op in item.values()}
    recommend = paths["/recommend"]["post"]["responses"]["200"]["links"]
    assert recommend["FeedbackOnIt"]["requestBody"] == {
        "recommendation_id": "$response.body#/recommendation_id"
    }
    tbms = paths["/history/tbms"]["get"]["responses"]["200"]["links"]
    assert tbms["FirstMachineLatest"]["parameters"] == {"query.tbm_id": "$response.body#/0/tbm_id"}
    assert tbms["FirstMachineNextStroke"]["requestBody"] == {
        "tbm_id": "$response.body#/0/tbm_id"
    }
    feedback = paths["/feedback"]["post"]["responses"]["201"]["links"]
    for link in (*recommend.values(), *tbms.values(), *feedback.values()):
        assert link["operationId"] in ops
    # Followed by hand: the first machine listed has a latest state and a life series.
    client.post("/recommend", json={"cutter_life": full_life(), "tbm_id": "LINKED"})
    first = client.get("/history/tbms").json()[0]["tbm_id"]
    assert client.get("/history/latest", params={"tbm_id": first}).status_code == 200
    assert client.get("/history/life", params={"tbm_id": first}).status_code == 200


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [
        ("OPTIONS", "/feedback", "GET, POST"),
        ("DELETE", "/feedback", "GET, POST"),
        ("PUT", "/recommend", "POST"),
        ("OPTIONS", "/history/tbms", "GET"),
        ("POST", "/healthz", "GET"),
    ],
)
def test_405_names_every_method_of_the_resource(client, method, path, allow):
    reply = client.request(method, path)
    assert reply.status_code == 405
    assert reply.headers["allow"] == allow
