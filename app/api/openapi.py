"""The served OpenAPI schema, made to state what this service enforces.

FastAPI's schema is built from the routes once; what depends on the running service is added
here to a copy, per set of loaded models:
- the cutter counts of the loaded models: ``cutter_life`` (and every cutter index) of
  ``POST /recommend`` and ``POST /evaluate`` gets the length of the model that will answer (the
  named one, the one ``TBM_FLEET`` maps the ``tbm_id`` to, else the active one), and ``model``
  the ids that are loaded; rebuilt after ``POST /models/reload`` changes the set;
- the API key: declared (with its 401) on the operations that need one only when the service
  runs with ``TBM_API_KEY``; an open service declares none;
- the 422 of the rules JSON Schema cannot state (a plan's moves go inward, a cutter is changed
  once, a feedback's plan fits its recommendation's cutterhead), with an example each;
- links between operations, so that a client (or a stateful fuzzer) can follow a
  recommendation to its feedback and a machine to its history.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI

from app.api.deps import keys_configured
from app.core.config import Settings
from app.services.registry import ModelSet
from tbmsim.config import SiteConfig

RECOMMEND = "recommend_recommend_post"
EVALUATE = "evaluate_evaluate_post"
CREATE_FEEDBACK = "create_feedback_feedback_post"
LIST_FEEDBACK = "list_feedback_feedback_get"
EXPORT_FEEDBACK = "export_feedback_feedback_export_get"
LATEST = "latest_history_latest_get"
LIFE = "life_history_life_get"
SECURITY_SCHEME = "APIKeyHeader"

UNAUTHORIZED = {
    "description": "Missing or wrong X-API-Key (the service runs with TBM_API_KEY); a wrong "
    "key is refused like a missing one.",
    "content": {
        "application/json": {
            "schema": {"$ref": "#/components/schemas/ErrorMessage"},
            "example": {"detail": "missing or wrong X-API-Key header"},
        }
    },
}


def _error(field: list[Any], msg: str, kind: str) -> dict[str, Any]:
    name = ".".join(str(p) for p in field[1:])
    return {"detail": [{"loc": field, "msg": msg, "type": kind}], "message": f"{name}: {msg}"}


def _plan_rule_examples(prefix: list[str]) -> dict[str, Any]:
    return {
        "outward_move": {
            "summary": "a move that is not inward (to must be below from)",
            "value": _error(
                [*prefix, "move"],
                "cutter 3 -> 9 is an outward move; cutters only move inward",
                "plan_rule",
            ),
        },
        "moved_twice": {
            "summary": "one cutter moved twice",
            "value": _error([*prefix, "move"], "a cutter is moved more than once", "plan_rule"),
        },
        "replaced_and_moved": {
            "summary": "one cutter both replaced and moved",
            "value": _error([*prefix, "move"], "cutter 4 is both replaced and moved", "plan_rule"),
        },
    }


PLAN_RULES = (
    "A plan's moves go inward (`to` < `from`), no cutter is moved twice, and no cutter is both "
    "replaced and moved: rules across items that JSON Schema cannot state; each is a 422 "
    "naming the field (`type` `plan_rule`)."
)


def _unprocessable(description: str, examples: dict[str, Any]) -> Callable[[dict[str, Any]], None]:
    def document(operation: dict[str, Any]) -> None:
        response = operation.setdefault("responses", {}).setdefault("422", {})
        response["description"] = f"Validation error. {description}"
        content = response.setdefault("content", {}).setdefault("application/json", {})
        content.setdefault("schema", {"$ref": "#/components/schemas/HTTPValidationError"})
        content["examples"] = examples

    return document


def _sizes(n: int, plan: bool) -> dict[str, Any]:
    """What a head of ``n`` cutters asks of a state (and a plan): the length, and indices."""
    index = {"maximum": n - 1}
    sizes: dict[str, Any] = {
        "cutter_life": {"minItems": n, "maxItems": n},
        "blocky_broken": {"items": index},
    }
    if plan:
        sizes["replace"] = {"items": index}
        sizes["move"] = {"items": {"properties": {"from": index, "to": index}}}
    return sizes


def _by_count(models: ModelSet) -> dict[int, list[str]]:
    return models.cutter_counts()


def _model_property(models: ModelSet, description: str) -> dict[str, Any]:
    return {
        "anyOf": [{"type": "string", "enum": sorted(models.models)}, {"type": "null"}],
        "description": description,
    }


def _recommend_branches(models: ModelSet) -> list[dict[str, Any]]:
    branches: list[dict[str, Any]] = [
        {"properties": {"model": {"enum": ids}, **_sizes(n, plan=False)}, "required": ["model"]}
        for n, ids in _by_count(models).items()
    ]
    fleet = models.fleet
    for tbm_id, model_id in sorted(fleet.items()):
        n = models.models[model_id].n_cutters
        branches.append(
            {
                "properties": {
                    "model": {"type": "null"},
                    "tbm_id": {"const": tbm_id},
                    **_sizes(n, plan=False),
                },
                "required": ["tbm_id"],
            }
        )
    if models.active is not None:
        default: dict[str, Any] = {
            "model": {"type": "null"},
            **_sizes(models.active.n_cutters, plan=False),
        }
        if fleet:
            default["tbm_id"] = {"not": {"enum": sorted(fleet)}}
        branches.append({"properties": default})
    return branches


def _evaluate_branches(models: ModelSet) -> list[dict[str, Any]]:
    branches: list[dict[str, Any]] = [
        {"properties": {"model": {"enum": ids}, **_sizes(n, plan=True)}, "required": ["model"]}
        for n, ids in _by_count(models).items()
    ]
    # Without a model named: the active model's site, else the default site.
    n = models.active.n_cutters if models.active is not None else SiteConfig().n_cutters
    branches.append({"properties": {"model": {"type": "null"}, **_sizes(n, plan=True)}})
    return branches


def _counts_text(models: ModelSet) -> str:
    counts = _by_count(models)
    return "; ".join(f"{n} ({', '.join(ids)})" for n, ids in counts.items()) or "none"


def _state_models(schema: dict[str, Any], models: ModelSet | None) -> None:
    schemas = schema["components"]["schemas"]
    if models is None or not models.models:
        return
    served = _counts_text(models)
    for name, branches, whose in (
        ("RecommendRequest", _recommend_branches(models), "the model that answers"),
        ("EvaluateRequest", _evaluate_branches(models), "the model that scores it"),
    ):
        body = schemas[name]
        body["anyOf"] = branches
        body["properties"]["model"] = _model_property(
            models, body["properties"]["model"].get("description", "Model id.")
        )
        body["description"] = (
            f"`cutter_life` has one value per cutter of {whose} (loaded now: {served} "
            "cutters), and every cutter index is below that count."
        )


def _length_example(models: ModelSet | None) -> dict[str, Any]:
    n = 41
    if models is not None and models.active is not None:
        n = models.active.n_cutters
    return {
        "summary": "a state with fewer values than the model's cutters",
        "value": _error(
            ["body", "cutter_life"],
            f"expected {n} values (model critic-plan-0 has {n} cutters), got {n - 1}; the "
            f"loaded models serve {n} (critic-plan-0) cutters: name one in 'model' or map the "
            "tbm_id in TBM_FLEET",
            "length_mismatch",
        ),
    }


def _document_rules(schema: dict[str, Any], models: ModelSet | None) -> None:
    paths = schema["paths"]
    length = (
        "`cutter_life` must have as many values as the answering model has cutters (the body "
        "schema lists the counts loaded at this moment; a reload can change them)."
    )
    _unprocessable(length, {"length_mismatch": _length_example(models)})(
        paths["/recommend"]["post"]
    )
    _unprocessable(
        f"{length} {PLAN_RULES}",
        {"length_mismatch": _length_example(models), **_plan_rule_examples(["body"])},
    )(paths["/evaluate"]["post"])
    _unprocessable(
        "`performed` must fit the recommendation's cutterhead (indices below its cutter "
        f"count), which only the stored recommendation knows. {PLAN_RULES}",
        {
            "outside_the_head": {
                "summary": "a cutter index the recommendation's head does not have",
                "value": _error(
                    ["body", "performed", "replace"],
                    "cutter index 41 is outside 0..40",
                    "plan_rule",
                ),
            },
            **_plan_rule_examples(["body", "performed"]),
        },
    )(paths["/feedback"]["post"])


def _example_state(n: int) -> list[float]:
    life = [1.0] * n
    life[n - 1], life[n // 2] = 0.05, 0.0
    return life


def _request_examples(schema: dict[str, Any], models: ModelSet | None) -> None:
    """A request that each body operation answers with success (given the key), for clients
    to start from; sized for the active model (the default site before start-up)."""
    active = models.active if models is not None else None
    n = active.n_cutters if active is not None else SiteConfig().n_cutters
    examples = {
        ("/recommend", "post"): {
            "cutter_life": _example_state(n),
            "blocky_broken": [n // 2],
            "tbm_id": "TBM-1",
            "stroke": 412,
        },
        ("/evaluate", "post"): {
            "cutter_life": _example_state(n),
            "replace": [n - 1, n // 2],
            "move": [],
            "blocky_broken": [n // 2],
        },
        ("/feedback", "post"): {
            "recommendation_id": "c0273a0c-e7b8-4551-bfa5-bae9fa17d21f",
            "decision": "modified",
            "performed": {"replace": [n - 1], "move": []},
            "operator": "kari",
            "comment": "no time to move 38",
        },
    }
    for (path, method), example in examples.items():
        body = schema["paths"][path][method]["requestBody"]["content"]["application/json"]
        body["example"] = example


def _security(schema: dict[str, Any], settings: Settings) -> None:
    keyed = keys_configured(settings)
    for item in schema["paths"].values():
        for operation in item.values():
            if not isinstance(operation, dict) or "security" not in operation:
                continue
            if keyed:
                operation["responses"].setdefault("401", UNAUTHORIZED)
            else:
                # Open service: nothing to send, and nothing is refused for its absence.
                del operation["security"]
                operation["responses"].pop("401", None)
    if not keyed:
        schema["components"].pop("securitySchemes", None)


LINKS: dict[tuple[str, str, str], dict[str, Any]] = {
    ("/recommend", "post", "200"): {
        "FeedbackOnIt": {
            "operationId": CREATE_FEEDBACK,
            "requestBody": {"recommendation_id": "$response.body#/recommendation_id"},
            "description": "Record what was done with this recommendation.",
        },
        "ItsFeedback": {
            "operationId": LIST_FEEDBACK,
            "parameters": {"query.recommendation_id": "$response.body#/recommendation_id"},
        },
        "MachineLatest": {
            "operationId": LATEST,
            "parameters": {"query.tbm_id": "$response.body#/tbm_id"},
            "description": "The machine's last state (when the request named its tbm_id).",
        },
        "MachineLife": {
            "operationId": LIFE,
            "parameters": {"query.tbm_id": "$response.body#/tbm_id"},
        },
    },
    ("/feedback", "post", "201"): {
        "Listed": {
            "operationId": LIST_FEEDBACK,
            "parameters": {"query.recommendation_id": "$response.body#/recommendation_id"},
        },
        "Exported": {
            "operationId": EXPORT_FEEDBACK,
            "parameters": {"query.recommendation_id": "$response.body#/recommendation_id"},
        },
    },
    ("/history/tbms", "get", "200"): {
        "FirstMachineLatest": {
            "operationId": LATEST,
            "parameters": {"query.tbm_id": "$response.body#/0/tbm_id"},
            "description": "The last state of the first machine listed.",
        },
        "FirstMachineLife": {
            "operationId": LIFE,
            "parameters": {"query.tbm_id": "$response.body#/0/tbm_id"},
        },
        "FirstMachineNextStroke": {
            "operationId": RECOMMEND,
            "requestBody": {"tbm_id": "$response.body#/0/tbm_id"},
            "description": "A recommendation for the first machine's next state.",
        },
    },
}


def _links(schema: dict[str, Any]) -> None:
    for (path, method, status), links in LINKS.items():
        schema["paths"][path][method]["responses"][status]["links"] = copy.deepcopy(links)


def served_schema(base: dict[str, Any], settings: Settings, models: ModelSet | None) -> dict:
    schema = copy.deepcopy(base)
    _security(schema, settings)
    _state_models(schema, models)
    _document_rules(schema, models)
    _request_examples(schema, models)
    _links(schema)
    return schema


def install(app: FastAPI, settings: Settings) -> None:
    """Serve :func:`served_schema`, rebuilt when the set of loaded models changes."""
    build: Callable[[], dict[str, Any]] = app.openapi
    cached: list[Any] = [None, None]  # the ModelSet it was built for, the schema

    def openapi() -> dict[str, Any]:
        registry = getattr(app.state, "registry", None)
        # Before start-up (no models loaded yet) the schema states no cutter count.
        models = registry.current if registry is not None else None
        if cached[1] is None or cached[0] is not models:
            cached[1] = served_schema(build(), settings, models)
            cached[0] = models
        return cached[1]

    app.openapi = openapi  # type: ignore[method-assign]
