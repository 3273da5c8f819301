"""The operator's pages: the advisor at ``/``, the history and the models views.

Pages are rendered on the server from what the service already holds (models, stored
recommendations); the advisor's interaction (recommend, what-if, feedback) runs in the browser
against the JSON API through the plain ES modules under ``app/static/js``.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse
from fastapi.templating import Jinja2Templates

from app.api.deps import DatabaseDep, RegistryDep, SettingsDep, keys_configured
from app.db import crud
from app.schemas import LifeSeries
from app.services.advisor import held_out_of
from app.services.registry import ModelSet

router = APIRouter(include_in_schema=False)

TEMPLATES = Jinja2Templates(directory=Path(__file__).resolve().parents[2] / "templates")
HISTORY_MACHINES = 20
HISTORY_ROWS = 10
CHART_POINTS = 200

# Life colour scale, shared with app/static/js/cutterhead.js: red (worn) to green (new); a
# broken cutter (life 0) gets its own dark colour so it never reads as "almost worn".
LIFE_STOPS = (
    (0.0, (215, 48, 31)),
    (0.25, (252, 141, 89)),
    (0.5, (254, 224, 139)),
    (0.75, (145, 207, 96)),
    (1.0, (26, 152, 80)),
)
BROKEN_COLOUR = "#3b0b0b"


def life_colour(life: float) -> str:
    if life <= 0:
        return BROKEN_COLOUR
    life = min(life, 1.0)
    for (lo, c_lo), (hi, c_hi) in zip(LIFE_STOPS, LIFE_STOPS[1:], strict=False):
        if life <= hi:
            f = (life - lo) / (hi - lo)
            rgb = (round(a + (b - a) * f) for a, b in zip(c_lo, c_hi, strict=True))
            return "#{:02x}{:02x}{:02x}".format(*rgb)
    return "#{:02x}{:02x}{:02x}".format(*LIFE_STOPS[-1][1])


def _model_rows(current: ModelSet) -> list[dict[str, Any]]:
    rows = []
    for model_id, checkpoint in sorted(current.models.items()):
        site = checkpoint.site_config
        rows.append(
            {
                "id": model_id,
                "algorithm": checkpoint.algorithm,
                "n_cutters": checkpoint.n_cutters,
                "active": model_id == current.active_id,
                "diameter": site.cutterhead_diameter,
                "track_spacing": site.track_spacing,
                "min_good": site.min_good_cutters,
                "manifest": checkpoint.manifest.model_dump(mode="json"),
                # What the advisor page says of its held-out test: the model's and the best
                # rule's mean reward per episode and the paired difference (no per-seed lists).
                "held_out": held_out_of(checkpoint.manifest.evaluation),
            }
        )
    return rows


@router.get("/", response_class=HTMLResponse)
def advisor_page(
    request: Request, registry: RegistryDep, database: DatabaseDep, settings: SettingsDep
) -> HTMLResponse:
    current = registry.current
    models = _model_rows(current)
    with database.reading() as session:
        machines = crud.tbm_summaries(session)
    # The whole manifest stays off the page; its held-out comparison is shown next to the plan.
    page_models = [
        {
            **{k: v for k, v in m.items() if k not in ("manifest", "held_out")},
            "evaluation": None if m["held_out"] is None else asdict(m["held_out"]),
        }
        for m in models
    ]
    return TEMPLATES.TemplateResponse(
        request,
        "advisor.html",
        {
            "page": "advisor",
            "models": page_models,
            "active_model": current.active_id,
            "fleet": current.fleet,
            "machines": machines,
            "api_key_required": keys_configured(settings),
        },
    )


def _heatmap(series: LifeSeries) -> dict[str, Any]:
    """Cells of the life-per-position chart: one column per stroke, one row per cutter."""
    points = series.points
    n = series.n_cutters
    width, left, top, row_h = 900.0, 56.0, 12.0, 8.0
    col_w = (width - left - 8) / max(len(points), 1)
    cells = []
    for k, point in enumerate(points):
        label = f"stroke {point.stroke}" if point.stroke is not None else f"state {k + 1}"
        for i, value in enumerate(point.cutter_life):
            cells.append(
                {
                    "x": round(left + k * col_w, 2),
                    # The outermost cutter on top, as on the drawn cutterhead's radius.
                    "y": round(top + (n - 1 - i) * row_h, 2),
                    "w": round(col_w + 0.02, 2),
                    "h": row_h,
                    "fill": life_colour(value),
                    "title": f"{label}, cutter {i}: life {value:.2f}",
                }
            )
    step = max(1, math.ceil(n / 10))
    y_ticks = [
        {"i": i, "y": top + (n - 1 - i) * row_h + row_h * 0.75} for i in range(0, n, step)
    ]
    x_step = max(1, math.ceil(len(points) / 8))
    x_ticks = [
        {
            "x": left + (k + 0.5) * col_w,
            "label": str(p.stroke) if p.stroke is not None else f"#{k + 1}",
        }
        for k, p in enumerate(points)
        if k % x_step == 0
    ]
    height = top + n * row_h
    return {
        "width": width,
        "height": height + 40,
        "plot_bottom": height,
        "left": left,
        "cells": cells,
        "y_ticks": y_ticks,
        "x_ticks": x_ticks,
        "count": len(points),
    }


def _position_line(series: LifeSeries, position: int) -> dict[str, Any]:
    """One cutter position's life over the strokes, as a polyline (0 at the bottom)."""
    points = series.points
    width, left, top, plot_h = 900.0, 56.0, 10.0, 160.0
    step = (width - left - 8) / max(len(points) - 1, 1)
    coords = []
    dots = []
    for k, point in enumerate(points):
        value = point.cutter_life[position]
        x = round(left + k * step, 2)
        y = round(top + (1 - value) * plot_h, 2)
        coords.append(f"{x},{y}")
        label = f"stroke {point.stroke}" if point.stroke is not None else f"state {k + 1}"
        dots.append({"x": x, "y": y, "fill": life_colour(value),
                     "title": f"{label}: life {value:.2f}"})
    return {
        "width": width,
        "height": top + plot_h + 24,
        "left": left,
        "right": width - 8,
        "polyline": " ".join(coords),
        "dots": dots,
        "y_ticks": [{"label": f"{v:.1f}", "y": top + (1 - v) * plot_h} for v in (0, 0.5, 1)],
        "position": position,
    }


@router.get("/ui/history", response_class=HTMLResponse)
def history_page(
    request: Request,
    database: DatabaseDep,
    settings: SettingsDep,
    tbm_id: str | None = None,
    # Text, not int: a mistyped link must still give the page, not a JSON error body.
    position: Annotated[str | None, Query(max_length=8)] = None,
) -> HTMLResponse:
    with database.reading() as session:
        machines = crud.tbm_summaries(session)
        selected = tbm_id or (machines[0].tbm_id if machines else None)
        groups = [
            {
                "tbm_id": m.tbm_id,
                "rows": crud.recent_recommendations(session, m.tbm_id, HISTORY_ROWS),
            }
            for m in machines[:HISTORY_MACHINES]
        ]
        untagged = crud.recent_recommendations(session, None, HISTORY_ROWS, untagged=True)
        if untagged:
            groups.append({"tbm_id": None, "rows": untagged})
        # No stored id holds a NUL (refused on input), and PostgreSQL errors on one in a query.
        known = selected is not None and "\x00" not in selected
        series = crud.life_series(session, selected, CHART_POINTS) if known else None
    chart = line = None
    if series is not None and series.points:
        chart = _heatmap(series)
        # Default: the outermost cutter, the one that wears fastest.
        shown = int(position) if position and position.isdecimal() else None
        if shown is not None and shown >= series.n_cutters:
            shown = None
        line = _position_line(series, series.n_cutters - 1 if shown is None else shown)
    return TEMPLATES.TemplateResponse(
        request,
        "history.html",
        {
            "page": "history",
            "machines": machines,
            "selected": selected,
            "groups": groups,
            "chart": chart,
            "line": line,
            "n_cutters": series.n_cutters if series is not None else 0,
            "legend": [{"life": v / 4, "fill": life_colour(v / 4)} for v in range(5)],
            # A server-rendered page has no key to check: with keys configured it shows no
            # operator's name or comment (GET /feedback with a key lists them).
            "people_hidden": keys_configured(settings),
            "broken_colour": BROKEN_COLOUR,
        },
    )


@router.get("/ui/models", response_class=HTMLResponse)
def models_page(request: Request, registry: RegistryDep) -> HTMLResponse:
    current = registry.current
    return TEMPLATES.TemplateResponse(
        request,
        "models.html",
        {
            "page": "models",
            "models": _model_rows(current),
            "active_model": current.active_id,
            "errors": sorted(current.errors.items()),
        },
    )
