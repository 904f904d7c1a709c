"""The compensation terms of the loop effects and the compensation flown by the loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import REF_SIGNALS, reference_compensation
from napas_gpt.export.pipeline import export_all
from napas_gpt.sim.compensation import (
    crosstalk_terms,
    delay_terms,
    eddy_terms,
    gain_terms,
    oracle_compensation,
)
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.reference import Reference
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.testing import carrier_spec
from napas_gpt.testing import term_coefficient as _coef
from napas_gpt.twin.loop_effects import EddyDamping, ForceCrosstalk, SensorPeriodicError

M = NAPAS_MASSES


def test_builders_cancel_the_effect_force():
    t = crosstalk_terms({("z", "x"): 0.02, ("z", "y"): -0.015}, M)
    assert _coef(t, "z", {"acc_x": 1}) == pytest.approx(-0.02 * M[0])
    assert _coef(t, "z", {"acc_y": 1}) == pytest.approx(0.015 * M[1])
    t = eddy_terms({"x": 20.0, "z": 40.0}, 10.0)
    assert _coef(t, "x", {"vel_x": 1}) == 20.0 and _coef(t, "z", {"vel_z": 1}) == 40.0
    assert _coef(t, "z", {"vel_y": 2}) == -10.0
    t = delay_terms(1e-3, ["x", "rz"], M)
    assert _coef(t, "x", {"jerk_x": 1}) == pytest.approx(M[0] * 1e-3)
    assert _coef(t, "rz", {"jerk_rz": 1}) == pytest.approx(M[5] * 1e-3)
    t = gain_terms({"z": 0.01}, M, gravity=9.81)
    assert _coef(t, "z", {}) == pytest.approx(-0.01 / 1.01 * M[2] * 9.81)
    with pytest.raises(NapasError, match="must be > -1"):
        gain_terms({"z": -1.0}, M)


def test_reference_signals_carry_the_exact_jerk(short_move):
    ref = Reference.from_trajectory(short_move)
    sig = ref.signals()
    assert sig.shape == (len(short_move), 24)
    np.testing.assert_array_equal(sig[:, REF_SIGNALS.index("jerk_y")], short_move.jerk[:, 1])
    np.testing.assert_array_equal(sig[:, REF_SIGNALS.index("vel_y")], short_move.vel[:, 1])
    no_jerk = dataclasses.replace(ref, jerk=None)  # central differences of acc
    np.testing.assert_allclose(no_jerk.signals()[:, 18:], sig[:, 18:], atol=0.05 * 5.0)


def _z_rms(result):
    return (result.ref[..., 2] - result.q[..., 2]).pow(2).mean(-1).sqrt()


def test_oracle_compensation_removes_the_crosstalk_and_lift(
    light_twin, controller, short_move, tmp_path
):
    effects = [ForceCrosstalk(), EddyDamping(), SensorPeriodicError()]
    plant = plant_from_twin(light_twin, effects=effects)
    comp = oracle_compensation(
        plant, controller.masses, Reference.from_trajectory(short_move).signals()
    )
    assert [e["effect"] for e in comp.not_compensable] == ["sensor_periodic_error"]
    result = export_all(carrier_spec(comp), tmp_path, formats=["torchscript"], n_check=200)
    runs = simulate(
        short_move,
        controller,
        plant,
        feedforward="oracle",
        compensation=[None, result["torchscript"], comp],
        seed=3,
        shared_noise=True,
    )
    rms = _z_rms(runs)
    assert rms[1] < 0.3 * rms[0]  # measured: the crosstalk + lift z error nearly vanishes
    # the artifact's function and the literal evaluator fly the same wrench
    assert torch.max(torch.abs(runs.f_ff[1] - runs.f_ff[2])) < 1e-9
    assert runs.meta["feedforward"][1]["compensation"]["out_of_domain_fraction"] == 0.0
    u, _ = reference_compensation(comp, Reference.from_trajectory(short_move).signals())
    expected = runs.f_ff[0] + u
    assert torch.max(torch.abs(runs.f_ff[1] - expected)) < 1e-9


def test_no_compensation_is_bit_identical(light_twin, controller, short_move, tmp_path):
    plant = plant_from_twin(light_twin, effects=[ForceCrosstalk()])
    gp_only = export_all(carrier_spec(), tmp_path, formats=["torchscript"], n_check=200)
    path = gp_only["torchscript"]
    auto = simulate(short_move, controller, plant, feedforward=path, seed=5)
    off = simulate(short_move, controller, plant, feedforward=path, seed=5, compensation=None)
    assert torch.equal(auto.q, off.q) and torch.equal(auto.f_ff, off.f_ff)
    assert "compensation" not in auto.meta["feedforward"][0]
    with pytest.raises(NapasError, match="exported without a compensation"):
        simulate(short_move, controller, plant, feedforward=path, compensation=path)
