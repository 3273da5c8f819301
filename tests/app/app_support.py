"""Constants and helpers the service tests share with their conftest.

A module of its own, not ``from conftest import ...``: every test folder has a ``conftest``
module, and with two folders in one pytest run the name would resolve to the wrong one.
"""

from __future__ import annotations

from tbmsim.config import SiteConfig

# 1 m head with 0.1 m tracks: round(4.5) + 1 = 5 cutters.
SMALL_SITE = SiteConfig(cutterhead_diameter=1.0)
SMALL_N = SMALL_SITE.n_cutters
DEFAULT_N = SiteConfig().n_cutters
API_KEY = "s3cret-key"
# Held-out paired difference (mean, 95% low, high) to the site's rule in two fixture manifests.
HELD_OUT = {"small-replace-worse": (-0.5, -0.6, -0.4), "small-replace-better": (0.3, 0.1, 0.5)}


def full_life(n: int = DEFAULT_N, **changes: float) -> list[float]:
    life = [1.0] * n
    for key, value in changes.items():
        life[int(key.lstrip("c"))] = value
    return life
