"""napas_gpt.sim.solver: the solver settings are checked once, with one-line errors."""

from __future__ import annotations

import dataclasses

import pytest

from napas_gpt.errors import NapasError
from napas_gpt.sim.config import SimConfig
from napas_gpt.sim.solver import DEFAULT_OPTIONS, LoopOptions


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"initial_state": "settled"}, "initial_state must be 'equilibrium' or 'rest'"),
        ({"method": "euler"}, "method must be 'fixed_point' or 'dense'"),
        ({"tol": 0.0}, "tol must be > 0 m"),
        ({"tol": float("nan")}, "tol must be > 0 m"),
        ({"max_iter": 0}, "max_iter and block_length must be >= 1"),
        ({"block_length": 0}, "max_iter and block_length must be >= 1"),
    ],
)
def test_bad_options_are_one_line_errors(kwargs, match):
    with pytest.raises(NapasError, match=match) as err:
        LoopOptions(**kwargs)
    assert "\n" not in str(err.value)


def test_sim_config_gives_the_same_options():
    assert SimConfig().loop_options() == DEFAULT_OPTIONS == LoopOptions()
    tuned = dataclasses.replace(SimConfig(), tol=1e-10, method="dense", initial_state="rest")
    assert tuned.loop_options() == LoopOptions(tol=1e-10, method="dense", initial_state="rest")
