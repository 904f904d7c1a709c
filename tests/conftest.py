"""Shared fixtures: small twin datasets (a coarse grid keeps the suite fast)."""

from __future__ import annotations

from pathlib import Path

import pytest

from napas_gpt.config import register_all
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import Twin, build_twin

ROOT = Path(__file__).resolve().parents[1]

# The YAML under conf/ selects the packages' structured configs: store them before any
# test composes a config (as every script does at import).
register_all()


@pytest.fixture(scope="session")
def twin_cfg():
    return twin_config()


@pytest.fixture(scope="session")
def twin(twin_cfg) -> Twin:
    return build_twin(twin_cfg)


@pytest.fixture(scope="session")
def small_grid() -> GridSpec:
    # 4 mm step over the paper's range: 23 x 23 points, 3 repetitions.
    return GridSpec(step=0.004, repetitions=3)


@pytest.fixture(scope="session")
def small_dataset(twin, small_grid):
    return grid_experiment(twin, small_grid, seed=0)
