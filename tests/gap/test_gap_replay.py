"""Sim side and the gap: exact equivalent force, backends, sample rate, controller checks."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.errors import NapasError
from napas_gpt.gap.backends import available_backends, replay_with
from napas_gpt.gap.candidates import (
    ActuatorDelay,
    EddyDamping,
    ExogenousTerm,
    FittedCandidate,
    signals_from_log,
)
from napas_gpt.gap.replay import (
    build_sim_model,
    compute_gap,
    controller_config,
    mass_second_difference,
    replay,
    zoh_average,
)

MASSES = np.asarray(NAPAS_MASSES)


def _nominal(log):
    return build_sim_model({"fs": 2000.0}, log)


def test_equivalent_force_recovers_a_force_disturbance(controller):
    rng = np.random.default_rng(0)
    n_probe = synthetic_log(controller).t.shape[0]
    d = np.cumsum(rng.standard_normal((n_probe, 6)), axis=0) * 1e-3  # smooth-ish forces
    real = synthetic_log(controller, terms=[ExogenousTerm("d", "force", d)])
    model = _nominal(real)
    gap = compute_gap(real, replay(real, model), model.masses)
    # f_eq is A d exactly (the ZOH average of the input force), from sample 2 on.
    assert np.allclose(gap.force[2:], zoh_average(d)[2:], atol=1e-8)
    # and the error gap is e_real - e_sim (the sim tracks without the disturbance)
    assert np.abs(gap.error[:, 2]).max() > 1e-7


def test_equivalent_force_of_a_measurement_error_is_m_d2_s(controller):
    n = synthetic_log(controller).t.shape[0]
    t = np.arange(n) / controller.fs
    s = np.zeros((n, 6))
    s[:, 2] = 3e-9 * np.sin(2 * np.pi * 37.0 * t)
    real = synthetic_log(controller, terms=[ExogenousTerm("s", "measurement", s)])
    model = _nominal(real)
    gap = compute_gap(real, replay(real, model), model.masses)
    assert np.allclose(
        gap.force[2:], mass_second_difference(s, MASSES, 1 / controller.fs)[2:], atol=1e-9
    )


def test_wound_up_real_integrator_is_a_constant_force_gap(controller):
    # The real stage dwelt with a constant 0.7 N z disturbance before logging: its
    # integrator holds it. The sim (no disturbance) starts at its own equilibrium.
    n = synthetic_log(controller).t.shape[0]
    d = np.zeros((n, 6))
    d[:, 2] = 0.7
    real = synthetic_log(controller, terms=[ExogenousTerm("d", "force", d)])
    model = _nominal(real)
    gap = compute_gap(real, replay(real, model), model.masses)
    assert np.allclose(gap.force[2:, 2], 0.7, atol=1e-9)
    assert np.abs(gap.error[:, 2]).max() < 1e-12  # invisible in the tracking error


@pytest.mark.skipif("torch" not in available_backends(), reason="closed-loop simulator absent")
def test_backends_agree_with_in_loop_terms(controller):
    log = synthetic_log(controller, noise=5e-9)
    model = _nominal(log)
    sig = signals_from_log(log, model.masses)
    terms = [
        FittedCandidate(EddyDamping(), np.array([20.0, 15.0, 8.0]), {}).loop_term(sig),
        FittedCandidate(ActuatorDelay(), np.zeros(0), {"delay": 3.7e-4}).loop_term(sig),
    ]
    a = replay_with("torch", log, model, terms, sig)
    b = replay_with("linear", log, model, terms, sig)
    assert np.abs(a.q - b.q).max() < 1e-12
    assert np.abs(a.f_fb - b.f_fb).max() < 1e-8


def test_sample_rate_other_than_the_sims_is_an_error(controller):
    log = synthetic_log(controller)
    with pytest.raises(NapasError, match="sample_rate 2000 Hz differs from the sim's 1000 Hz"):
        build_sim_model({"fs": 1000.0}, log)
    assert build_sim_model({"fs": None}, log).fs == 2000.0  # null follows the log


def test_log_made_with_another_controller(controller):
    other = controller_config(controller)
    other["bandwidth_hz"] = [20.0] * 6
    log = synthetic_log(controller, meta={"controller": other})
    with pytest.raises(NapasError, match="another controller .*bandwidth_hz"):
        build_sim_model({"fs": 2000.0}, log)
    model = build_sim_model({"fs": 2000.0, "controller_mismatch": "use_log"}, log)
    assert model.controller.axes[0].bandwidth_hz == 20.0
    assert any("rebuilt from the log" in note for note in model.notes)
    same = synthetic_log(controller, meta={"controller": controller_config(controller)})
    assert build_sim_model({"fs": 2000.0}, same).notes == []


def test_zoh_average_and_second_difference_are_the_plant_relation(controller):
    # y[k] - 2y[k-1] + y[k-2] = Ts^2/(2m) (F[k-1] + F[k-2]) for the exact ZOH plant.
    log = synthetic_log(controller)
    model = _nominal(log)
    trace = replay(log, model)
    force = trace.f_fb + trace.f_ff - model.gravity_wrench
    lhs = mass_second_difference(trace.y, MASSES, 1 / controller.fs)
    assert np.allclose(lhs[2:], zoh_average(force)[2:], atol=1e-8)
