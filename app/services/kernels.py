"""The numba kernels a request can run, compiled (or loaded from numba's cache) in one call: at
start-up, so that no request pays for a compile (seconds), and in the Docker image's build, so
that a container's start loads them from the image's cache."""

from __future__ import annotations

from app.services.planner import warm_up_planner
from tbmsim.actions import warm_up_kernels
from tbmsim.checkpoint.networks import warm_up_network_kernels

__all__ = ["warm_up"]


def warm_up() -> None:
    """Every kernel of ``POST /recommend``: decoding and applying plans, the critic's values of
    plans, and the planner option's rollouts (whose warm-up also runs the urgency rule and the
    entry's candidate families)."""
    warm_up_kernels()
    warm_up_network_kernels()
    warm_up_planner()
