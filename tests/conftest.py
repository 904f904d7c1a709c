"""Shared fixtures: small twin datasets (a coarse grid keeps the suite fast), a quick exact
GP on one, and the CLI configs composed from ``conf/``."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from napas_gpt.config import register_all
from napas_gpt.sim.control import design_controller
from napas_gpt.testing import quick_exact_model, small_twin_split
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import Twin, build_twin

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"

# The YAML under conf/ selects the packages' structured configs: store them before any
# test composes a config (as every script does at import).
register_all()


@pytest.fixture(scope="module")
def single_thread():
    """One torch thread for a module of small loop ops: on a shared 2-core machine intra-op
    threads only add contention (10x slower under load). Restored after the module."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def controller():
    """The paper's 9.5 Hz, 2 kHz validation controller (:func:`design_controller`'s default)."""
    return design_controller()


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


@pytest.fixture(scope="module")
def data():
    """``(dataset, split)`` of :func:`~napas_gpt.testing.small_twin_split`, once per module."""
    return small_twin_split()


@pytest.fixture(scope="module")
def exact(data):
    """A quick exact GP fit on ``data`` (:func:`~napas_gpt.testing.quick_exact_model`)."""
    return quick_exact_model(*data)


@pytest.fixture(scope="module")
def val_data(data):
    """``(w, y)`` of ``data``'s validation split."""
    ds, split = data
    return ds.w[split.val], ds.y[split.val]


@pytest.fixture(scope="session")
def compose_config():
    """``compose_config(name, overrides=None)``: the CLI config ``conf/<name>.yaml`` as the
    scripts compose it."""

    def _compose(name: str, overrides: list[str] | None = None):
        with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
            return compose(config_name=name, overrides=overrides or [])

    return _compose


@pytest.fixture(scope="module")
def light_twin(twin):
    """The twin without its expensive random-field effect (the dense loop calls F_dist per step)."""
    light = copy.deepcopy(twin)
    light.effects["magnet_inconsistency"].enabled = False
    return light
