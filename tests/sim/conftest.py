"""Fixtures of the simulator tests: one thread, a short move, a short
validation config and its small predictor."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf
from sim_helpers import SHORT

from napas_gpt.sim.trajectory import xy_path
from napas_gpt.testing import quick_predictor
from napas_gpt.twin.plant import build_twin

FS = 2000.0
TS = 1.0 / FS


@pytest.fixture(scope="module", autouse=True)
def _single_thread(single_thread):
    """Every simulator test module runs on one torch thread (``tests/conftest.py``)."""


@pytest.fixture(scope="module")
def short_move():
    """20 mm +y at 20 mm/s (~1.9 s): motion, constant velocity and settling."""
    return xy_path(
        [[0.03, 0.02], [0.03, 0.04]], 0.02, 0.2, 5.0, 200.0, TS, lead_in=0.2, lead_out=0.5
    )


@pytest.fixture(scope="session")
def short_cfg(twin_cfg):
    """The validation config on :data:`SHORT`. No between-repetition air-mount offsets: the
    small test predictor (3 coarse grid repetitions, untrained hyperparameters) cannot
    extrapolate over new offsets."""
    twin = OmegaConf.merge(twin_cfg, {"drift": {"between_std": [0.0] * 6}})
    return OmegaConf.create({"twin": twin, "seed": 1, "trajectory": SHORT})


@pytest.fixture(scope="session")
def short_predictor(short_cfg, tmp_path_factory):
    """A small exported predictor of the ``short_cfg`` twin (600 points, no training)."""
    path = tmp_path_factory.mktemp("predictor") / "predictor.pt"
    return quick_predictor(build_twin(short_cfg.twin), path, num_points=600, adam_steps=0)
