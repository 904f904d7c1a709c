"""Fixtures of the simulator tests: the 9.5 Hz stage controller, a short move, a light twin."""

from __future__ import annotations

import pytest

from napas_gpt.sim.control import design_controller
from napas_gpt.sim.trajectory import xy_path

FS = 2000.0
TS = 1.0 / FS


@pytest.fixture(scope="module", autouse=True)
def _single_thread(single_thread):
    """Every simulator test module runs on one torch thread (``tests/conftest.py``)."""


@pytest.fixture(scope="module")
def controller():
    return design_controller(9.5, FS)


@pytest.fixture(scope="module")
def short_move():
    """20 mm +y at 20 mm/s (~1.9 s): motion, constant velocity and settling."""
    return xy_path(
        [[0.03, 0.02], [0.03, 0.04]], 0.02, 0.2, 5.0, 200.0, TS, lead_in=0.2, lead_out=0.5
    )
