"""Operator feedback as the service exports it and the trainer reads it back.

``GET /feedback/export`` (``app``) writes one row per feedback, joined with the recommendation
it answers; ``trainer retrain`` reads the same rows, from that export's JSON lines or straight
from the service's database. The columns below are that contract: the service writes exactly
these keys (a test holds them together), and plans in them are in the JSON shape of
:func:`tbmsim.actions.plan_to_json` (``replace`` and ``move`` split into two columns each).
"""

from __future__ import annotations

__all__ = ["DECISIONS", "EXPORT_COLUMNS", "OPTIONAL_COLUMNS"]

# What an operator can answer a recommendation with.
DECISIONS = ("accepted", "rejected", "modified")

# Column order of the export (CSV header; JSON line keys).
EXPORT_COLUMNS: tuple[str, ...] = (
    "feedback_id",
    "feedback_created_at",
    "decision",
    "operator",
    "comment",
    "recommendation_id",
    "recommendation_created_at",
    "tbm_id",
    "stroke",
    "model_id",
    "algorithm",
    "cutter_life",
    "blocky_broken",
    "replace",
    "move",
    "performed_replace",
    "performed_move",
    "estimated_reward",
    "do_nothing_reward",
    "q_value",
    "baseline_replace",
    "baseline_move",
    "baseline_reward",
    # The feedback id this decision corrects (null for a first decision); a decision that a
    # later row corrects is superseded. Added with the stroke ledger (issue 15): exports saved
    # before it lack the key, and readers take it as null.
    "corrects",
)

# Columns an export saved by an earlier service may lack.
OPTIONAL_COLUMNS: tuple[str, ...] = ("corrects",)
