"""The gap: the equivalent force of a force or measurement disturbance is exact."""

from __future__ import annotations

import numpy as np
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.gap.equivalent_force import compute_gap, mass_second_difference, zoh_average
from napas_gpt.gap.sim_model import build_sim_model, resimulate
from napas_gpt.gap.terms import exogenous_term

MASSES = np.asarray(NAPAS_MASSES)


def _gap(real):
    model = build_sim_model({"fs": 2000.0}, real)
    return compute_gap(real, resimulate(real, model), model.masses)


def test_equivalent_force_recovers_a_force_disturbance(controller):
    rng = np.random.default_rng(0)
    n_probe = synthetic_log(controller).t.shape[0]
    d = np.cumsum(rng.standard_normal((n_probe, 6)), axis=0) * 1e-3  # smooth-ish forces
    real = synthetic_log(controller, terms=[exogenous_term("d", "force", d, controller.fs)])
    gap = _gap(real)
    # f_eq is A d exactly (the ZOH average of the input force), from sample 2 on.
    assert np.allclose(gap.force[2:], zoh_average(d)[2:], atol=1e-8)
    # and the error gap is e_real - e_sim (the sim tracks without the disturbance)
    assert np.abs(gap.error[:, 2]).max() > 1e-7


def test_equivalent_force_of_a_measurement_error_is_m_d2_s(controller):
    n = synthetic_log(controller).t.shape[0]
    t = np.arange(n) / controller.fs
    s = np.zeros((n, 6))
    s[:, 2] = 3e-9 * np.sin(2 * np.pi * 37.0 * t)
    real = synthetic_log(controller, terms=[exogenous_term("s", "measurement", s, controller.fs)])
    gap = _gap(real)
    assert np.allclose(
        gap.force[2:], mass_second_difference(s, MASSES, 1 / controller.fs)[2:], atol=1e-9
    )


def test_wound_up_real_integrator_is_a_constant_force_gap(controller):
    # The real stage dwelt with a constant 0.7 N z disturbance before logging: its
    # integrator holds it. The sim (no disturbance) starts at its own equilibrium.
    n = synthetic_log(controller).t.shape[0]
    d = np.zeros((n, 6))
    d[:, 2] = 0.7
    real = synthetic_log(controller, terms=[exogenous_term("d", "force", d, controller.fs)])
    gap = _gap(real)
    assert np.allclose(gap.force[2:, 2], 0.7, atol=1e-9)
    assert np.abs(gap.error[:, 2]).max() < 1e-12  # invisible in the tracking error


def test_nan_samples_and_their_stencil_are_invalid(controller):
    real = synthetic_log(controller)
    real.q[100:110, 0] = np.nan
    gap = _gap(real)
    assert not gap.valid[:2].any() and not gap.valid[100:112].any()
    assert gap.valid[112] and gap.nan_segments == [(100, 110)]
    assert np.isnan(gap.force[100:112]).all() and np.isfinite(gap.force[112:]).all()
