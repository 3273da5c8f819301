"""Shared fixtures of the trainer tests: a 5-cutter, 40-stroke site so that tiny agents train in
well under a second per hundred steps."""

from __future__ import annotations

import pytest
import torch

from tbmsim.config import SiteConfig

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def small_site() -> SiteConfig:
    # round((0.5 - 0.05) / 0.1) + 1 = 5 cutters, 25 action values.
    return SiteConfig(cutterhead_diameter=1.0, strokes_per_episode=40)


@pytest.fixture(scope="session")
def small_site_file(tmp_path_factory, small_site) -> str:
    from tbmsim.config import save_config

    path = tmp_path_factory.mktemp("site") / "small-site.yaml"
    save_config(small_site, path)
    return str(path)
