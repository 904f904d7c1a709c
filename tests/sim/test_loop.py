"""napas_gpt.sim.loop.simulate: batched settling reproduces the quasi-static grid; the log
layout; bad input."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import load_log, save_log
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import design_controller
from napas_gpt.sim.feedforward import load_feedforward_predictor
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.reference import Reference
from napas_gpt.sim.solver import LoopOptions
from napas_gpt.sim.trajectory import xy_path
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.loop_effects import (
    ActuatorDelay,
    GainError,
)
from napas_gpt.twin.plant import AirMountDrift, Sensors, Twin

FS = 2000.0
TS = 1.0 / FS


def test_grid_settling_reproduces_quasi_static_grid(twin):
    """100 grid points settled in one batch: F_z command = fz_ff - F_dist within the noise.

    At 1 kHz (same 9.5 Hz loop) to halve the twin's F_dist evaluations (100 x 1501 samples).
    """
    fs = 1000.0
    controller = design_controller(9.5, fs)
    quiet = copy.deepcopy(twin)
    quiet.drift = AirMountDrift(within_std=(0.0,) * 6)  # pose fixed at the offset
    quiet.sensors = Sensors(force_noise=0.0)  # generator without its measurement noise
    offset = np.array([3e-6, -2e-6, 1e-6, 4e-6, -3e-6, 6e-6])
    grid = GridSpec(step=0.01, repetitions=1)  # 10 x 10 points over [0.01, 0.1] m
    dataset = grid_experiment(quiet, grid, seed=0, offsets=offset[None, :])
    xy = grid.points()
    assert len(xy) == 100
    position = np.zeros((len(xy), 6))
    position[:, :2] = xy
    settle = Reference.constant(position, duration=1.5, ts=1.0 / fs)
    result = simulate(
        settle,
        controller,
        quiet,
        seed=1,
        pose_offset=offset,
        options=LoopOptions(initial_state="rest"),
    )
    tail = slice(-500, None)  # last 0.5 s, > 10 time constants of the slowest pole
    fz_command = (result.f_fb + result.f_ff)[:, tail, 2].mean(dim=1).numpy()
    expected = dataset.fz  # = m g - F_dist(w_true), no force noise
    # Noise floor of the averaged command: 5 nm sensor noise through the controller.
    assert np.abs(fz_command - expected).max() < 2e-3
    # It settled from an empty integrator (the disturbance is ~3 N, not 0).
    assert np.abs(dataset.y).max() > 2.0
    assert float(result.error[:, :100, 2].abs().max()) > 1e-5


def test_log_layout(twin, controller, short_move, tmp_path):
    result = simulate(short_move, controller, twin, seed=5)
    log = load_log(save_log(result.to_log(), tmp_path / "sim.npz"))
    assert log.sample_rate == FS and len(log) == len(short_move)
    assert np.allclose(log.f_ff[:, 2].mean(), NAPAS_MASSES[2] * 9.81, atol=1.0)
    assert np.array_equal(log.q, result.q_meas[0].numpy())
    assert log.meta["constant_velocity"] and "controller" in log.meta


def test_bad_input(twin, controller, short_move, tmp_path):
    with pytest.raises(NapasError, match="outside the stage range"):
        xy_path([[0.01, 0.01], [0.2, 0.01]], 0.01, 0.1, 1.0, 10.0, TS)
    with pytest.raises(NapasError, match="vmax"):
        xy_path([[0.01, 0.01], [0.02, 0.01]], 0.0, 0.1, 1.0, 10.0, TS)
    # A 0.4 kg plant under a controller designed for 9.4 kg: refused, margins in the message.
    light = RigidBodyPlant(masses=(0.4,) * 3 + NAPAS_MASSES[3:])
    with pytest.raises(NapasError, match="refusing to simulate.*phase margin"):
        simulate(short_move, controller, light)
    with pytest.raises(NapasError, match="Hz"):
        simulate(short_move, design_controller(9.5, 1000.0), twin)
    with pytest.raises(NapasError, match="oracle"):
        simulate(short_move, controller, RigidBodyPlant(), feedforward="oracle")
    with pytest.raises(NapasError, match="batch sizes disagree"):
        simulate(short_move, controller, twin, feedforward=[None, "oracle"], batch=3)
    with pytest.raises(NapasError, match="initial_state"):
        simulate(short_move, controller, twin, options=LoopOptions(initial_state="settled"))
    with pytest.raises(NapasError, match="force_disturbance"):
        simulate(short_move, controller, twin, force_disturbance=np.zeros((5, 6)))
    with pytest.raises(NapasError, match="does not exist"):
        load_feedforward_predictor(tmp_path / "missing.pt")
    with pytest.raises(NapasError, match="delay"):
        ActuatorDelay(delay=-1e-3)
    with pytest.raises(NapasError, match="unknown axis"):
        GainError(axes=["w"])
    with pytest.raises(NapasError, match="not a DynamicEffect"):
        RigidBodyPlant(effects=[twin.effects["tilt_trend"]])
    out_of_range = Reference.constant([0.2, 0.05, 0, 0, 0, 0], 0.1, TS)
    with pytest.raises(NapasError, match="stage range"):
        simulate(out_of_range, controller, twin)
    with pytest.raises(NapasError, match="expected a Twin"):
        plant_from_twin(object())  # type: ignore[arg-type]
    assert isinstance(twin, Twin)
