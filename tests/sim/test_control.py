"""Tests for the per-axis loop-shaped controller, cross-checked against python-control."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.signal
import torch

from napas_gpt.constants import AXIS_NAMES, NAPAS_MASSES
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import (
    check_stable,
    closed_loop_poles,
    complementary_sensitivity,
    design_axis_controller,
    design_controller,
    frequency_grid,
    loop_analysis,
    loop_frequency_response,
    process_sensitivity,
    rigid_body_feedforward,
    sensitivity,
    zoh_double_integrator,
)
from napas_gpt.sim.lifted import LiftedLoop
from napas_gpt.sim.profile import fourth_order_profile

MASS = 9.4
BANDWIDTH = 9.5
FS = 2000.0
RESPONSE_RTOL = 1e-9


@pytest.fixture(scope="module")
def axis():
    return design_axis_controller(MASS, BANDWIDTH, FS)


@pytest.fixture(scope="module")
def engine(axis):
    """The simulator's lifted closed loop, whose x axis is ``axis`` on the mass ``MASS``."""
    stage = design_controller(BANDWIDTH, FS)
    np.testing.assert_array_equal(stage.axes[0].num, axis.num)
    np.testing.assert_array_equal(stage.axes[0].den, axis.den)
    assert NAPAS_MASSES[0] == MASS
    return LiftedLoop(stage, NAPAS_MASSES)


def axis_loop(engine, reference, force_disturbance=None, feedforward=None):
    """``(position, error, controller force)`` of the x loop from rest, run by the engine.

    Plant force ``u + feedforward + force_disturbance`` on the exact ZOH double integrator,
    as :mod:`napas_gpt.sim.lifted` runs every axis.
    """
    r = np.asarray(reference, dtype=np.float64)
    force = np.zeros_like(r)
    for extra in (force_disturbance, feedforward):
        if extra is not None:
            force = force + np.asarray(extra, dtype=np.float64)
    y = engine.run(
        torch.as_tensor(r).reshape(1, -1, 1),
        torch.as_tensor(force).reshape(1, -1, 1),
        torch.tensor([0]),
        "rest",
        torch.zeros(1, 1, dtype=torch.float64),
    )[0, :, 0]
    position = y[:, 0].numpy()
    return position, r - position, y[:, 2].numpy()


def python_control_loop(axis, mass=MASS, own_tustin=False):
    """(C_d, P_d) as python-control systems.

    ``own_tustin``: discretise the continuous controller with python-control instead of
    wrapping our discrete coefficients.
    """
    if own_tustin:
        controller = control.sample_system(
            control.tf(axis.num_continuous, axis.den_continuous), axis.ts, method="tustin"
        )
    else:
        # Equal-length z^-1 polynomials are the same arrays as z polynomials.
        controller = control.tf(axis.num, axis.den, axis.ts)
    plant = control.sample_system(control.tf([1.0], [mass, 0.0, 0.0]), axis.ts, method="zoh")
    return controller, plant


def closed_loop(controller, plant):
    # In state-space form: the transfer-function form of this 6th-order loop, with its
    # poles clustered near z = 1, loses ~1e-7 in python-control's conversion.
    return control.feedback(control.ss(controller) * control.ss(plant))


def relative_error(actual, expected):
    return np.max(np.abs(np.asarray(actual) - np.asarray(expected))) / np.max(np.abs(expected))


def test_continuous_controller_matches_loop_shaping_rules(axis):
    wc = 2 * math.pi * BANDWIDTH
    s = control.tf("s")
    shape = (
        (s + wc / 5.0)
        / s
        * (s / (wc / 3.0) + 1)
        / (s / (wc * 3.0) + 1)
        * (wc * 8.0) ** 2
        / (s**2 + 2 * 0.7 * (wc * 8.0) * s + (wc * 8.0) ** 2)
    )
    reference = axis.gain * shape
    num, den = (np.array(x[0][0]) for x in control.tfdata(reference))
    scale, own_scale = den[0], axis.den_continuous[0]
    np.testing.assert_allclose(axis.num_continuous / own_scale, num / scale, rtol=1e-12)
    np.testing.assert_allclose(axis.den_continuous / own_scale, den / scale, rtol=1e-12)
    # The gain puts the continuous crossover exactly at the target.
    loop = axis.continuous_frequency_response(BANDWIDTH) / (MASS * (2j * math.pi * BANDWIDTH) ** 2)
    assert abs(loop) == pytest.approx(1.0, rel=1e-12)


def test_tustin_coefficients_match_python_control(axis):
    controller, _ = python_control_loop(axis, own_tustin=True)
    num, den = (np.array(x[0][0]) for x in control.tfdata(controller))
    num, den = num / den[0], den / den[0]
    assert axis.den[0] == 1.0
    assert len(axis.num) == len(num) and len(axis.den) == len(den)
    assert relative_error(axis.num, num) < RESPONSE_RTOL
    assert relative_error(axis.den, den) < RESPONSE_RTOL


def test_step_impulse_and_forced_closed_loop_responses_match_python_control(axis, engine):
    controller, plant = python_control_loop(axis)
    reference_system = closed_loop(controller, plant)
    n = 3000
    times = np.arange(n) * axis.ts

    step = control.step_response(reference_system, times)
    position, _, _ = axis_loop(engine, np.ones(n))
    assert relative_error(position, step.outputs) < RESPONSE_RTOL

    # python-control's discrete impulse has unit area: one sample of height 1/Ts. Its
    # own result is ~1.6e-9 off here (see test_closed_loop_against_extended_precision),
    # so the cross-check allows 3e-9.
    impulse = control.impulse_response(reference_system, times)
    pulse = np.zeros(n)
    pulse[0] = 1.0 / axis.ts
    position, _, _ = axis_loop(engine, pulse)
    assert relative_error(position, impulse.outputs) < 3e-9

    profile = fourth_order_profile(0.04, 0.05, 0.5, 20.0, 2000.0, ts=axis.ts)
    reference = profile.evaluate(times)[0]
    forced = control.forced_response(reference_system, times, reference)
    position, error, _ = axis_loop(engine, reference)
    assert relative_error(position, forced.outputs) < RESPONSE_RTOL
    np.testing.assert_allclose(error, reference - position, rtol=0, atol=0)


def extended_precision_loop(axis, reference, digits=40):
    """Closed loop of the same difference equations in ``digits``-digit arithmetic."""
    mpmath = pytest.importorskip("mpmath")
    with mpmath.workdps(digits):
        b = [mpmath.mpf(float(x)) for x in axis.num]
        a = [mpmath.mpf(float(x)) for x in axis.den]
        ts, mass = mpmath.mpf(1) / mpmath.mpf(axis.fs), mpmath.mpf(MASS)
        state = [mpmath.mpf(0)] * (len(a) - 1)
        position = velocity = mpmath.mpf(0)
        out = []
        for r in reference:
            out.append(position)
            error = mpmath.mpf(float(r)) - position
            force = b[0] * error + state[0]
            state = [
                (state[i + 1] if i + 1 < len(state) else 0) + b[i + 1] * error - a[i + 1] * force
                for i in range(len(state))
            ]
            position, velocity = (
                position + ts * velocity + ts**2 / (2 * mass) * force,
                velocity + ts / mass * force,
            )
        return np.array([float(x) for x in out])


def test_closed_loop_against_extended_precision(axis, engine):
    """The engine's float64 loop is accurate to ~1e-11 of an exact (40-digit) evaluation.

    Relative to the larger of the input and output scales: the lifted filter runs in
    deviation coordinates, so an (unphysical) 2000 m one-sample reference pulse costs
    rounding at its own scale, not at the 0.2 m response's.
    """
    n = 1500
    pulse = np.zeros(n)
    pulse[0] = 1.0 / axis.ts
    for reference in (np.ones(n), pulse):
        position, _, _ = axis_loop(engine, reference)
        exact = extended_precision_loop(axis, reference)
        scale = max(np.abs(exact).max(), np.abs(reference).max())
        assert np.abs(position - exact).max() / scale < 5e-11


def test_closed_loop_with_python_control_tustin_end_to_end(axis, engine):
    """Full chain with python-control's own discretisation.

    Its Tustin coefficients differ from ours by ~1e-12 relative (ours match an exact
    50-digit Tustin to ~1e-16); the integrator's near-cancelling DC gain amplifies that
    to ~1e-9 in the step response, hence the looser tolerance here.
    """
    controller, plant = python_control_loop(axis, own_tustin=True)
    n = 3000
    step = control.step_response(closed_loop(controller, plant), np.arange(n) * axis.ts)
    position, _, _ = axis_loop(engine, np.ones(n))
    assert relative_error(position, step.outputs) < 1e-8


def test_filter_matches_python_control_controller_response(axis):
    controller, _ = python_control_loop(axis)
    rng = np.random.default_rng(0)
    error = rng.standard_normal(2000) * 1e-6
    expected = control.forced_response(control.ss(controller), np.arange(2000) * axis.ts, error)
    ours = scipy.signal.lfilter(axis.num, axis.den, error)
    assert relative_error(ours, expected.outputs) < RESPONSE_RTOL


def test_process_sensitivity_matches_python_control(axis, engine):
    controller, plant = python_control_loop(axis)
    disturbance_to_position = control.feedback(control.ss(plant), control.ss(controller))
    n = 4000
    times = np.arange(n) * axis.ts
    force = np.where(times > 0.2, 1.0, 0.0)
    expected = control.forced_response(disturbance_to_position, times, force)
    position, error, _ = axis_loop(engine, np.zeros(n), force_disturbance=force)
    assert relative_error(position, expected.outputs) < RESPONSE_RTOL
    np.testing.assert_array_equal(error, -position)  # e = -PS f_d

    freq = np.logspace(-1, math.log10(FS / 2), 300, endpoint=False)
    z = np.exp(2j * np.pi * freq * axis.ts)
    reference = disturbance_to_position(z)
    response = loop_frequency_response(axis, freq_hz=freq)
    # python-control's state-space evaluation of this loop is only ~2e-9 accurate
    # (normwise; ~4e-7 pointwise where |PS| is tiny near Nyquist), so the cross-check
    # allows 5e-9 and a 40-digit evaluation checks ours at 1e-10.
    assert relative_error(response.process_sensitivity, reference) < 5e-9
    mpmath = pytest.importorskip("mpmath")
    with mpmath.workdps(40):

        def exact_process_sensitivity(f):
            z_inv = mpmath.exp(-2j * mpmath.pi * mpmath.mpf(float(f)) / mpmath.mpf(FS))
            c = sum(mpmath.mpf(float(x)) * z_inv**k for k, x in enumerate(axis.num)) / sum(
                mpmath.mpf(float(x)) * z_inv**k for k, x in enumerate(axis.den)
            )
            gain = (1 / mpmath.mpf(FS)) ** 2 / (2 * mpmath.mpf(MASS))
            p = gain * (z_inv + z_inv**2) / (1 - z_inv) ** 2
            return complex(p / (1 + c * p))

        exact = np.array([exact_process_sensitivity(f) for f in freq[::5]])
    assert relative_error(response.process_sensitivity[::5], exact) < 1e-10
    # The expanded (num, den) polynomial form is ill-conditioned near z = 1 (poles
    # clustered there); it is accurate to ~1e-6 at 0.1 Hz and better above.
    num, den = process_sensitivity(axis)
    polynomial = np.polyval(num[::-1], 1 / z) / np.polyval(den[::-1], 1 / z)
    assert np.max(np.abs(polynomial / reference - 1)) < 1e-5


def test_sensitivity_functions_are_consistent(axis):
    freq = frequency_grid(axis, 500)
    z_inv = np.exp(-2j * np.pi * freq * axis.ts)

    def evaluate(pair):
        num, den = pair
        return np.polyval(num[::-1], z_inv) / np.polyval(den[::-1], z_inv)

    s, t = evaluate(sensitivity(axis)), evaluate(complementary_sensitivity(axis))
    np.testing.assert_allclose(s + t, 1.0, atol=1e-6)
    response = loop_frequency_response(axis, freq_hz=freq)
    np.testing.assert_allclose(response.sensitivity + response.complementary_sensitivity, 1.0)
    np.testing.assert_allclose(
        response.process_sensitivity, response.plant * response.sensitivity, rtol=1e-12
    )
    num_p, den_p = zoh_double_integrator(MASS, FS)
    np.testing.assert_allclose(num_p, [0.0, axis.ts**2 / (2 * MASS), axis.ts**2 / (2 * MASS)])
    np.testing.assert_allclose(den_p, [1.0, -2.0, 1.0])


def test_closed_loop_poles_match_python_control(axis):
    controller, plant = python_control_loop(axis)
    expected = np.sort_complex(control.poles(closed_loop(controller, plant)))
    mine = np.sort_complex(closed_loop_poles(axis))
    np.testing.assert_allclose(mine, expected, atol=1e-6)
    assert np.max(np.abs(mine)) < 1.0


def test_margins_match_python_control_on_same_grid(axis):
    margins = loop_analysis(axis, MASS)
    grid = frequency_grid(axis, 4000)
    controller, plant = python_control_loop(axis)
    frd = control.frd(controller * plant, 2 * np.pi * grid)
    gm, pm, sm, w180, wc, wms = control.stability_margins(frd, returnall=True)
    assert len(wc) == 1
    assert margins.phase_margin_deg == pytest.approx(pm[0], abs=0.05)
    assert margins.bandwidth_hz == pytest.approx(wc[0] / (2 * np.pi), rel=1e-3)
    assert margins.crossover_frequencies_hz[0] == margins.bandwidth_hz
    # This loop is conditionally stable: one -180 deg crossing below crossover
    # (|L| > 1, gain reduction margin) and one above (the usual gain margin).
    gm_db = 20 * np.log10(gm)
    upper = gm_db[gm_db > 0].min()
    lower = gm_db[gm_db < 0].max()
    assert margins.gain_margin_db == pytest.approx(upper, rel=1e-3)
    assert margins.lower_gain_margin_db == pytest.approx(lower, rel=1e-3)
    assert margins.gain_margin_frequency_hz == pytest.approx(
        w180[gm_db > 0][np.argmin(gm_db[gm_db > 0])] / (2 * np.pi), rel=1e-3
    )
    assert margins.modulus_margin == pytest.approx(sm.min(), rel=1e-3)
    assert margins.peak_sensitivity_db == pytest.approx(-20 * np.log10(sm.min()), rel=1e-3)
    assert margins.modulus_margin_frequency_hz == pytest.approx(
        wms[np.argmin(sm)] / (2 * np.pi), rel=1e-3
    )


def test_default_design_is_sensible():
    stage = design_controller()
    assert len(stage) == 6
    assert stage.names == AXIS_NAMES
    assert stage.masses == NAPAS_MASSES == (9.4, 9.4, 9.4, 0.07, 0.07, 0.14)
    for name, margins in stage.margins().items():
        assert margins.stable, name
        assert margins.bandwidth_hz == pytest.approx(9.5, rel=0.10), name
        assert 30.0 <= margins.phase_margin_deg <= 60.0, name
        assert margins.gain_margin_db > 6.0, name
        assert margins.peak_sensitivity_db < 6.0, name
    assert stage["rz"] is stage.axes[5]
    assert stage["z"].mass == 9.4 and stage["rz"].mass == 0.14


def test_state_space_realises_the_transfer_function(axis):
    """The engine runs ``state_space()``; it must be the designed ``num / den``."""
    rng = np.random.default_rng(1)
    error = rng.standard_normal(600)
    expected = scipy.signal.lfilter(axis.num, axis.den, error)
    a, b, c, d = axis.state_space()
    x = np.zeros(a.shape[0])
    stepped = np.empty_like(error)
    for k, e in enumerate(error):
        stepped[k] = (c @ x + d[0] * e)[0]
        x = a @ x + b[:, 0] * e
    np.testing.assert_allclose(stepped, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


def test_stage_state_space_is_the_axes_block_diagonal():
    stage = design_controller()
    rng = np.random.default_rng(3)
    error = rng.standard_normal((200, 6)) * 1e-6
    expected = np.stack(
        [scipy.signal.lfilter(ax.num, ax.den, error[:, i]) for i, ax in enumerate(stage.axes)],
        axis=1,
    )
    a, b, c, d = stage.state_space()
    assert a.shape == (24, 24) and b.shape == (24, 6) and c.shape == (6, 24) and d.shape == (6, 6)
    x = np.zeros(24)
    stepped = np.empty_like(error)
    for k, e in enumerate(error):
        stepped[k] = c @ x + d @ e
        x = a @ x + b @ e
    np.testing.assert_allclose(stepped, expected, rtol=1e-10, atol=1e-10 * np.abs(expected).max())


def test_rigid_body_feedforward():
    acc = np.array([[1.0, -2.0, 0.5, 3.0, -1.0, 2.0], [0.0] * 6])
    force = rigid_body_feedforward(acc)
    expected = acc * np.array(NAPAS_MASSES)
    expected[:, 2] += 9.4 * 9.81
    np.testing.assert_allclose(force, expected, rtol=1e-15)
    np.testing.assert_allclose(
        rigid_body_feedforward(torch.tensor(acc), gravity=0.0).numpy(), acc * NAPAS_MASSES
    )
    np.testing.assert_allclose(rigid_body_feedforward(acc[0]), expected[0])
    with pytest.raises(NapasError, match="acc"):
        rigid_body_feedforward(np.zeros((4, 3)))
    with pytest.raises(NapasError, match="masses"):
        rigid_body_feedforward(acc, masses=(1.0, 2.0))


def test_feedforward_removes_rigid_body_tracking_error(axis, engine):
    """With exact m*a feedforward and a ZOH plant the error is only the ZOH mismatch."""
    profile = fourth_order_profile(0.04, 0.05, 0.5, 20.0, 2000.0, ts=axis.ts)
    times = np.arange(profile.n_samples + 400) * axis.ts
    pos, _, acc, _, _ = profile.evaluate(times)
    _, error_fb, _ = axis_loop(engine, pos)
    _, error_ff, _ = axis_loop(engine, pos, feedforward=MASS * acc)
    assert np.abs(error_ff).max() < 0.05 * np.abs(error_fb).max()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"bandwidth_hz": -9.5}, "bandwidth_hz"),
        ({"bandwidth_hz": 0.0}, "bandwidth_hz"),
        ({"mass": float("nan")}, "mass"),
        ({"fs": 0.0}, "fs"),
        ({"bandwidth_hz": 1000.0}, "Nyquist"),
        ({"lead_ratio": 0.5}, "lead_ratio"),
        ({"lowpass_damping": -0.7}, "lowpass_damping"),
        ({"bandwidth_hz": 400.0}, "unstable.*phase margin"),
    ],
)
def test_invalid_or_unstable_axis_designs_raise(kwargs, match):
    args = {"mass": MASS, "bandwidth_hz": BANDWIDTH, "fs": FS, **kwargs}
    with pytest.raises(NapasError, match=match):
        design_axis_controller(**args)


def test_unstable_stage_and_mismatched_plant_raise(axis):
    with pytest.raises(NapasError, match=r"axis 'x'.*unstable"):
        design_controller(bandwidth_hz=450.0)
    with pytest.raises(NapasError, match="masses"):
        design_controller(masses=(1.0, 2.0))
    with pytest.raises(NapasError, match="unknown design rule"):
        design_controller(lowpass_rato=6.0)
    # 10^4 times lighter plant: crossover pushed far above what 2 kHz supports.
    with pytest.raises(NapasError, match="unstable"):
        check_stable(axis, MASS * 1e-4)
    check_stable(axis)
    check_stable(design_controller(), NAPAS_MASSES)
    unstable = design_axis_controller(MASS, 400.0, FS, check_stability=False)
    margins = loop_analysis(unstable)
    assert not margins.stable and margins.spectral_radius > 1.0
