"""Tests for the discrete LTI axis / stage controller, against scipy.signal, python-control
and closed-form loop gains (no oracle is the module itself)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.optimize
import scipy.signal

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import controller_meta, design_controller
from napas_gpt.sim.lti_controller import (
    CONTROLLER_POLE_TOL,
    LTIAxisController,
    LTIStageController,
    check_lti_stable,
    closed_loop_state_poles,
    crossover_hz,
)

# A round rate, an odd (prime-ish, non-integer-period) one and a high one.
RATES = [2000.0, 3217.0, 7919.3]
MASS = 2.0


def filter_sections(fs: float) -> np.ndarray:
    """A notch, a resonant peak, a 2nd-order Butterworth low-pass and a 1st-order lead (a
    section with trailing zeros), placed at fixed fractions of ``fs``."""
    notch = np.hstack(scipy.signal.iirnotch(0.12 * fs, 4.0, fs))
    peak = np.hstack(scipy.signal.iirpeak(0.28 * fs, 10.0, fs))
    lowpass = scipy.signal.butter(2, 0.1 * fs, fs=fs, output="sos")[0]
    lead = np.array([2.0, -1.6, 0.0, 1.0, -0.5, 0.0])
    return np.vstack([notch, peak, lowpass, lead])


def stabilising_sections(fs: float, mass: float = MASS) -> np.ndarray:
    """The design controller (20 Hz crossover on ``mass``) as sections, plus a notch."""
    design = design_controller(20.0, fs, masses=(mass,) * 6).axes[0]
    notch = np.hstack(scipy.signal.iirnotch(0.2 * fs, 3.0, fs))
    return np.vstack([scipy.signal.tf2sos(design.num, design.den), notch])


def simulate(axis: LTIAxisController, e: np.ndarray) -> np.ndarray:
    """``u`` of the axis' state space from rest, by scipy's discrete simulator."""
    _, y, _ = scipy.signal.dlsim((*axis.state_space(), axis.ts), e)
    return y[:, 0]


def zoh_gain(f: np.ndarray, fs: float, mass: float) -> np.ndarray:
    """``|P_d|`` of the ZOH double integrator in closed form: ``Ts^2 cos(th) / (4 m sin^2 th)``,
    ``th = pi f / fs``, from ``P_d = Ts^2 / (2 m) (z + 1) / (z - 1)^2``."""
    theta = np.pi * np.asarray(f) / fs
    return np.cos(theta) / (4.0 * mass * fs**2 * np.sin(theta) ** 2)


def zoh_plant_ss(mass: float, fs: float) -> control.StateSpace:
    """python-control's ZOH discretisation (matrix exponential) of ``1 / (m s^2)``."""
    plant = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0 / mass]], [[1.0, 0.0]], [[0.0]])
    return control.c2d(plant, 1.0 / fs, "zoh")


def pure_gain_crossover(k: float, mass: float, fs: float) -> float:
    """``|k P_d| = 1`` in closed form: ``4 m (1 - c^2) = k Ts^2 c`` with ``c = cos(pi f / fs)``."""
    ts = 1.0 / fs
    c = (-k * ts**2 + math.sqrt(k**2 * ts**4 + 64.0 * mass**2)) / (8.0 * mass)
    return fs * math.acos(c) / math.pi


def assert_same_roots(mine: np.ndarray, oracle: np.ndarray, atol: float) -> None:
    """The two root sets agree one-to-one (optimal matching, so ordering does not matter)."""
    assert mine.shape == oracle.shape
    distance = np.abs(mine[:, None] - oracle[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(distance)
    assert np.max(distance[rows, cols]) < atol


def relative_error(mine: np.ndarray, oracle: np.ndarray) -> float:
    """Largest error relative to the response's peak (the notch's zero has no relative error)."""
    return float(np.max(np.abs(mine - oracle)) / np.max(np.abs(oracle)))


# --- realisations: time domain ------------------------------------------------------------


@pytest.mark.parametrize("fs", RATES)
def test_sos_state_space_runs_like_scipy_sosfilt(fs):
    """The cascade realisation the engine runs filters a random error exactly as sosfilt
    (scipy's own biquad cascade) does; its order is 2 per biquad plus 1 for the
    first-order section (trailing zeros trimmed)."""
    sections = filter_sections(fs)
    axis = LTIAxisController.from_sos(sections, fs, MASS)
    assert axis.order == 7 and axis.form == "sos"
    e = np.random.default_rng(0).standard_normal(600)
    np.testing.assert_allclose(simulate(axis, e), scipy.signal.sosfilt(sections, e), atol=1e-12)


def test_sections_with_a0_not_one_are_normalised():
    """A section scaled by 2 (``a0 = 2``) is the same filter: cascaded lfilter (which
    divides by ``a[0]``) is the oracle for the state space and the response."""
    fs = 3217.0
    sections = filter_sections(fs)
    sections[1] *= 2.0
    axis = LTIAxisController.from_sos(sections, fs, MASS)
    e = np.random.default_rng(1).standard_normal(400)
    oracle = e
    for row in sections:
        oracle = scipy.signal.lfilter(row[:3], row[3:], oracle)
    np.testing.assert_allclose(simulate(axis, e), oracle, atol=1e-12)
    assert axis.den[0] == 1.0
    f = np.linspace(1.0, 0.49 * fs, 300)
    _, h = scipy.signal.sosfreqz(filter_sections(fs), worN=f, fs=fs)
    assert relative_error(axis.frequency_response(f), h) < 1e-12


def test_impulse_response_markov_parameters_match_sosfilt():
    """``D, C B, C A B, ...`` of the realisation are the impulse response of the cascade."""
    fs = 7919.3
    sections = filter_sections(fs)
    a, b, c, d = LTIAxisController.from_sos(sections, fs, MASS).state_space()
    impulse = np.zeros(80)
    impulse[0] = 1.0
    oracle = scipy.signal.sosfilt(sections, impulse)
    markov = [d[0, 0]]
    power = np.eye(a.shape[0])
    for _ in range(79):
        markov.append((c @ power @ b)[0, 0])
        power = a @ power
    np.testing.assert_allclose(markov, oracle, atol=1e-13)


@pytest.mark.parametrize("fs", RATES)
def test_notch_blocks_its_frequency_and_passes_dc(fs):
    """An iirnotch section: gain 0 at f0, DC gain 1 (sum b / sum a), and its step response
    (scipy.signal.dstep of the realisation) settles to that DC gain."""
    f0 = 0.123 * fs
    row = np.hstack(scipy.signal.iirnotch(f0, 2.0, fs))
    axis = LTIAxisController.from_sos(row, fs, MASS)
    assert abs(axis.frequency_response(f0)) < 1e-12
    dc = row[:3].sum() / row[3:].sum()
    assert axis.frequency_response(0.0) == pytest.approx(dc, abs=1e-13)
    assert dc == pytest.approx(1.0, abs=1e-12)
    _, (step,) = scipy.signal.dstep((*axis.state_space(), axis.ts), n=400)
    assert step[0, 0] == pytest.approx(row[0], abs=1e-14)  # direct feedthrough first
    assert step[-1, 0] == pytest.approx(dc, abs=1e-10)


@pytest.mark.parametrize("fs", RATES)
def test_tf_form_runs_like_lfilter_and_is_normalised(fs):
    """``from_tf`` of unnormalised polynomials with trailing zeros: ``den[0] = 1``, zeros
    trimmed (the order is the true degree), and the realisation filters like lfilter."""
    num, den = scipy.signal.sos2tf(filter_sections(fs)[:2])
    axis = LTIAxisController.from_tf(
        np.concatenate([3.0 * num, [0.0, 0.0]]), np.concatenate([3.0 * den, [0.0]]), fs, MASS
    )
    assert axis.form == "tf" and axis.order == 4
    assert axis.den[0] == 1.0 and len(axis.num) == len(axis.den) == 5
    np.testing.assert_allclose(axis.num, num / den[0], rtol=1e-14)
    e = np.random.default_rng(2).standard_normal(500)
    np.testing.assert_allclose(simulate(axis, e), scipy.signal.lfilter(num, den, e), atol=1e-12)


def test_fir_tf_has_one_state_per_delay():
    """A pure FIR ``num`` over ``den = [1]`` is padded, not dropped: 3 taps, 2 states."""
    taps = [0.5, 0.3, 0.2]
    axis = LTIAxisController.from_tf(taps, [1.0], 2000.0, MASS)
    assert axis.order == 2
    e = np.random.default_rng(3).standard_normal(50)
    np.testing.assert_allclose(simulate(axis, e), np.convolve(e, taps)[:50], atol=1e-15)
    assert axis.poles().size == 2 and np.all(axis.poles() == 0.0)


def test_from_axis_is_the_design_realisation():
    """A design-family axis keeps its own DF2T realisation (its state is lfilter's ``zi``),
    with the mass overridable; it filters like lfilter on its polynomials."""
    design = design_controller(fs=3217.0).axes[4]
    axis = LTIAxisController.from_axis(design)
    assert axis.mass == design.mass and axis.fs == 3217.0 and axis.form == "tf"
    for mine, theirs in zip(axis.state_space(), design.state_space()):
        np.testing.assert_allclose(mine, theirs, rtol=1e-15, atol=0)
    assert LTIAxisController.from_axis(design, mass=0.5).mass == 0.5
    e = np.random.default_rng(4).standard_normal(300)
    oracle = scipy.signal.lfilter(design.num, design.den, e)
    np.testing.assert_allclose(simulate(axis, e), oracle, rtol=0, atol=1e-9 * np.abs(oracle).max())


# --- frequency responses ------------------------------------------------------------------


@pytest.mark.parametrize("fs", RATES)
def test_frequency_response_of_each_form_matches_scipy(fs):
    """sos against sosfreqz, tf against freqz and the ss built from the sos realisation
    against python-control's evaluation of the same matrices; scalars keep their shape."""
    sections = filter_sections(fs)
    f = np.linspace(0.0, 0.4999 * fs, 1001)
    _, oracle = scipy.signal.sosfreqz(sections, worN=f, fs=fs)
    sos = LTIAxisController.from_sos(sections, fs, MASS)
    assert relative_error(sos.frequency_response(f), oracle) < 1e-12

    num, den = scipy.signal.sos2tf(sections)
    tf = LTIAxisController.from_tf(num, den, fs, MASS)
    _, oracle_tf = scipy.signal.freqz(num, den, worN=f, fs=fs)
    assert relative_error(tf.frequency_response(f), oracle_tf) < 1e-12

    ss = LTIAxisController.from_ss(*sos.state_space(), fs, MASS)
    oracle_ss = control.ss(*sos.state_space(), 1.0 / fs).frequency_response(2 * np.pi * f)
    assert relative_error(ss.frequency_response(f), np.squeeze(oracle_ss.complex)) < 1e-10
    assert relative_error(ss.frequency_response(f), oracle) < 1e-10
    scalar = ss.frequency_response(0.1 * fs)
    assert np.shape(scalar) == ()
    assert scalar == pytest.approx(scipy.signal.sosfreqz(sections, [0.1 * fs], fs=fs)[1][0])


def test_ss_form_from_random_stable_system():
    """A random stable 4-state system given as flat lists: its transfer function (``num`` /
    ``den``), poles and response agree with python-control's ss on the same matrices."""
    rng = np.random.default_rng(5)
    fs = 3217.0
    q = rng.standard_normal((4, 4))
    a = q @ np.diag([0.9, -0.5, 0.3, 0.7]) @ np.linalg.inv(q)
    b, c, d = rng.standard_normal(4), rng.standard_normal(4), 0.3
    axis = LTIAxisController.from_ss(a.ravel().tolist(), b.tolist(), c.tolist(), d, fs, MASS)
    assert axis.order == 4 and axis.form == "ss" and axis.ts == pytest.approx(1.0 / fs)
    oracle = control.ss(a, b.reshape(4, 1), c.reshape(1, 4), [[d]], 1.0 / fs)
    assert_same_roots(axis.poles(), oracle.poles(), atol=1e-10)
    assert_same_roots(np.roots(axis.den), np.array([0.9, -0.5, 0.3, 0.7]), atol=1e-10)
    f = np.linspace(0.0, 0.49 * fs, 200)
    want = np.squeeze(oracle.frequency_response(2 * np.pi * f).complex)
    assert relative_error(axis.frequency_response(f), want) < 1e-10
    _, via_tf = scipy.signal.freqz(axis.num, axis.den, worN=f, fs=fs)
    assert relative_error(via_tf, want) < 1e-10


@pytest.mark.parametrize(
    "axis",
    [
        LTIAxisController.from_ss([], [], [], [[3.0]], 2000.0, MASS),
        LTIAxisController.from_sos([[3.0, 0.0, 0.0, 1.0, 0.0, 0.0]], 2000.0, MASS),
        LTIAxisController.from_tf([6.0, 0.0], [2.0, 0.0], 2000.0, MASS),
    ],
    ids=["ss", "sos", "tf"],
)
def test_static_gain_has_no_states(axis):
    """A pure gain of 3 in any form: no states, no poles, flat response 3, ``num/den = 3/1``."""
    assert axis.order == 0 and axis.poles().size == 0
    np.testing.assert_allclose(axis.frequency_response([0.0, 10.0, 999.0]), 3.0, rtol=1e-15)
    np.testing.assert_allclose(axis.num, [3.0])
    np.testing.assert_allclose(axis.den, [1.0])
    a, b, c, d = axis.state_space()
    assert a.shape == (0, 0) and b.shape == (0, 1) and c.shape == (1, 0) and d[0, 0] == 3.0


def test_sos_poles_and_transfer_function_match_scipy():
    """The realisation's poles are the sections' (sos2zpk) and ``num / den`` is the product
    of the section polynomials (np.polymul), normalised."""
    fs = 2000.0
    sections = filter_sections(fs)
    axis = LTIAxisController.from_sos(sections, fs, MASS)
    _, poles, _ = scipy.signal.sos2zpk(sections)
    assert_same_roots(axis.poles(), poles[np.abs(poles) > 0], atol=1e-12)
    num, den = np.ones(1), np.ones(1)
    for row in sections:
        num, den = np.polymul(num, row[:3]), np.polymul(den, row[3:])
    n = len(axis.num)
    np.testing.assert_allclose(axis.num, num[:n], atol=1e-14)
    np.testing.assert_allclose(axis.den, den[:n], atol=1e-14)
    np.testing.assert_array_equal(num[n:], 0.0)
    np.testing.assert_array_equal(den[n:], 0.0)


# --- crossover and closed loop ------------------------------------------------------------


@pytest.mark.parametrize("fs", RATES)
def test_crossover_of_a_pure_gain_is_closed_form(fs):
    """``|k P_d| = 1`` solved in closed form (:func:`pure_gain_crossover`)."""
    k = 2.0e5
    axis = LTIAxisController.from_tf([k], [1.0], fs, MASS)
    assert axis.bandwidth_hz == pytest.approx(pure_gain_crossover(k, MASS, fs), rel=1e-10)
    # ... which tends to the continuous double integrator's sqrt(k / m) / (2 pi) at low gain
    slow = LTIAxisController.from_tf([1.0], [1.0], fs, MASS)
    assert slow.bandwidth_hz == pytest.approx(math.sqrt(1.0 / MASS) / (2 * np.pi), rel=1e-6)


def test_crossover_of_a_double_differentiator_is_closed_form_or_nan():
    """``C = k (1 - z^-1)^2`` cancels the plant's double pole: ``|C P_d| = k Ts^2 cos(th) / m``,
    crossing 1 at ``cos(th) = m / (k Ts^2)`` if ``k Ts^2 > m``, never otherwise (nan)."""
    fs = 3217.0
    ts = 1.0 / fs
    for k, want in [
        (3.0 * MASS * fs**2, fs / np.pi * math.acos(1.0 / 3.0)),
        (0.5 * MASS * fs**2, math.nan),
    ]:
        axis = LTIAxisController.from_tf([k, -2.0 * k, k], [1.0], fs, MASS)
        got = crossover_hz(axis, MASS)
        if math.isnan(want):
            assert math.isnan(got) and math.isnan(axis.bandwidth_hz)
        else:
            assert k * ts**2 > MASS
            assert got == pytest.approx(want, rel=1e-10)
    zero = LTIAxisController.from_tf([0.0], [1.0], fs, MASS)
    assert math.isnan(zero.bandwidth_hz)


@pytest.mark.parametrize("fs", RATES)
def test_crossover_of_a_notched_design_by_bisection(fs):
    """The first ``|C P_d| = 1``, with ``C`` from sosfreqz and ``P_d`` in closed form,
    found by brentq: the design's 20 Hz (the notch is far above) at every rate."""
    sections = stabilising_sections(fs)
    axis = LTIAxisController.from_sos(sections, fs, MASS)

    def log_gain(f: float) -> float:
        _, h = scipy.signal.sosfreqz(sections, worN=[f], fs=fs)
        return float(np.log(np.abs(h[0]) * zoh_gain(f, fs, MASS)))

    want = scipy.optimize.brentq(log_gain, 1.0, 100.0, xtol=1e-12)
    assert axis.bandwidth_hz == pytest.approx(want, rel=1e-9)
    assert axis.bandwidth_hz == pytest.approx(20.0, rel=0.02)
    # the nominal mass is what bandwidth_hz uses: 4x the mass, ~half the crossover
    assert crossover_hz(axis, 4.0 * MASS) < 0.6 * axis.bandwidth_hz


@pytest.mark.parametrize("fs", RATES)
def test_closed_loop_poles_match_python_control_state_space(fs):
    """The loop's eigenvalues equal those of python-control's state-space feedback of the
    controller with its ZOH (matrix exponential) double integrator."""
    axis = LTIAxisController.from_sos(stabilising_sections(fs), fs, MASS)
    for mass in (MASS, 0.3 * MASS):
        loop = control.feedback(zoh_plant_ss(mass, fs) * control.ss(*axis.state_space(), 1 / fs))
        mine = closed_loop_state_poles(axis, mass)
        assert mine.size == axis.order + 2
        assert_same_roots(mine, loop.poles(), atol=1e-9)
    assert np.max(np.abs(closed_loop_state_poles(axis, MASS))) < 1.0


def test_closed_loop_poles_of_a_pure_gain_are_the_characteristic_roots():
    """No controller state: the roots of ``(z - 1)^2 + k Ts^2 / (2 m) (z + 1)``."""
    fs, k = 2000.0, 1.0e5
    g = k / (2.0 * MASS * fs**2)
    axis = LTIAxisController.from_tf([k], [1.0], fs, MASS)
    assert_same_roots(
        closed_loop_state_poles(axis, MASS), np.roots([1.0, g - 2.0, 1.0 + g]), atol=1e-12
    )


# --- padding and the stage ----------------------------------------------------------------


def test_padding_changes_no_output():
    """Decoupled padding states: same simulated output, same response, own poles unchanged,
    the extra eigenvalues distinct in ``[-0.5, 0]``, and the closed loop gains exactly them."""
    fs = 3217.0
    axis = LTIAxisController.from_sos(stabilising_sections(fs), fs, MASS)
    padded = axis.padded(axis.order + 3)
    assert padded.order == axis.order + 3 and padded.padding == 3
    assert axis.padded(axis.order) is axis and axis.padded(1) is axis
    e = np.random.default_rng(6).standard_normal(300)
    reference = simulate(axis, e)
    np.testing.assert_allclose(simulate(padded, e), reference, atol=1e-13 * np.abs(reference).max())
    f = np.linspace(0.0, 0.49 * fs, 50)
    np.testing.assert_array_equal(padded.frequency_response(f), axis.frequency_response(f))
    assert_same_roots(padded.poles(), axis.poles(), atol=1e-15)
    extra = np.linalg.eigvals(padded.a[axis.order :, axis.order :])
    assert np.all((extra.real >= -0.5) & (extra.real <= 0.0)) and np.all(extra.imag == 0)
    assert len(set(extra.real)) == 3
    expected = np.concatenate([closed_loop_state_poles(axis, MASS), extra])
    assert_same_roots(closed_loop_state_poles(padded, MASS), expected, atol=1e-9)


def test_stage_of_mixed_axes_pads_to_one_order():
    """Six axes of orders 0..6 (design axes converted): all padded to the largest, the
    masses and rate kept, the description overridable."""
    fs = 2000.0
    design = design_controller(fs=fs)
    axes = [
        LTIAxisController.from_tf([1e4], [1.0], fs, NAPAS_MASSES[0]),
        design.axes[1],
        LTIAxisController.from_sos(stabilising_sections(fs, NAPAS_MASSES[2]), fs, 9.4),
        *design.axes[3:],
    ]
    stage = LTIStageController.of(axes, NAPAS_MASSES, description="mixed")
    orders = [0, 4, 6, 4, 4, 4]
    assert [a.order for a in stage.axes] == [6] * 6
    assert [a.padding for a in stage.axes] == [6 - n for n in orders]
    assert stage.fs == fs and stage.masses == NAPAS_MASSES and stage.description == "mixed"
    assert isinstance(stage.axes[1], LTIAxisController) and stage.axes[1].form == "tf"
    assert "lti_controller" in LTIStageController.of(axes, NAPAS_MASSES).description
    f = np.array([1.0, 10.0, 300.0])
    np.testing.assert_allclose(
        stage.axes[3].frequency_response(f), design.axes[3].frequency_response(f), rtol=1e-12
    )


def test_stage_meta_has_bandwidths_only_when_every_axis_crosses():
    """``controller_meta`` reports each axis' crossover, or None if one has none (nan)."""
    fs = 2000.0
    crossing = [LTIAxisController.from_tf([1e4 * m], [1.0], fs, m) for m in NAPAS_MASSES]
    meta = LTIStageController.of(crossing, NAPAS_MASSES).controller_meta()
    assert meta.coefficient_form == "tf" and meta.fs == fs
    want = [pure_gain_crossover(1e4 * m, m, fs) for m in NAPAS_MASSES]
    np.testing.assert_allclose(meta.bandwidth_hz, want, rtol=1e-10)
    assert want[0] == pytest.approx(100.0 / (2 * np.pi), rel=1e-3)  # k / m = 1e4 on every axis
    silent = [*crossing[:5], LTIAxisController.from_tf([0.0], [1.0], fs, NAPAS_MASSES[5])]
    assert LTIStageController.of(silent, NAPAS_MASSES).controller_meta().bandwidth_hz is None


# --- errors -------------------------------------------------------------------------------


def assert_one_line(err: pytest.ExceptionInfo, *parts: str) -> None:
    message = str(err.value)
    assert "\n" not in message
    for part in parts:
        assert part in message, (part, message)


def test_stage_needs_six_axes_and_masses():
    axes = [LTIAxisController.from_tf([1.0], [1.0], 2000.0, 1.0)] * 6
    with pytest.raises(NapasError) as err:
        LTIStageController.of(axes[:5], NAPAS_MASSES)
    assert_one_line(err, "LTIStageController", "need 6 axes and masses", "got 5 and 6")
    with pytest.raises(NapasError) as err:
        LTIStageController.of(axes, NAPAS_MASSES[:4])
    assert_one_line(err, "got 6 and 4")


def test_stage_needs_one_rate():
    axes = [LTIAxisController.from_tf([1.0], [1.0], 2000.0, 1.0)] * 5
    axes.append(LTIAxisController.from_tf([1.0], [1.0], 3217.0, 1.0))
    with pytest.raises(NapasError) as err:
        LTIStageController.of(axes, NAPAS_MASSES)
    assert_one_line(err, "different rates", "2000.0", "3217.0")


def test_meta_without_coefficients_is_refused():
    """Design settings only (no sos / tf / ss) cannot be run as an LTI stage."""
    meta = controller_meta(design_controller())
    with pytest.raises(NapasError) as err:
        LTIStageController.from_meta(meta, NAPAS_MASSES, "<run.npz>")
    assert_one_line(err, "<run.npz>", "carries no coefficients")


def _stage_with(axis_index: int, axis: LTIAxisController, fs: float = 2000.0):
    axes = [LTIAxisController.from_sos(stabilising_sections(fs, m), fs, m) for m in NAPAS_MASSES]
    axes[axis_index] = axis
    return LTIStageController.of(axes, NAPAS_MASSES)


def test_check_lti_stable_accepts_stabilising_axes_and_the_design():
    """Integrators (``|z| = 1``) are fine; design-family axes (no ``poles()``) work too."""
    stage = _stage_with(0, LTIAxisController.from_sos(stabilising_sections(2000.0), 2000.0, MASS))
    assert np.max(np.abs(stage.axes[0].poles())) == pytest.approx(1.0, abs=1e-12)
    check_lti_stable(stage)
    check_lti_stable(design_controller())
    check_lti_stable(design_controller(), [m * 3.0 for m in NAPAS_MASSES])


def test_check_lti_stable_names_the_unstable_controller_pole():
    """A controller pole at ``1 + 2e-6``: refused at the default tolerance with the axis and
    the pole, accepted at a looser one (its closed loop is stable)."""
    fs = 2000.0
    pole = 1.0 + 2.0e-6
    assert pole > 1.0 + CONTROLLER_POLE_TOL
    sections = stabilising_sections(fs, NAPAS_MASSES[3])
    # the design's integrator (z = 1), pushed outside the unit circle
    row = next(i for i, r in enumerate(sections) if np.min(np.abs(np.roots(r[3:]) - 1)) < 1e-9)
    roots = np.roots(sections[row, 3:])
    roots[np.argmin(np.abs(roots - 1.0))] = pole
    sections[row, 3:] = np.real(np.poly(roots)) * sections[row, 3]
    stage = _stage_with(3, LTIAxisController.from_sos(sections, fs, NAPAS_MASSES[3]))
    with pytest.raises(NapasError) as err:
        check_lti_stable(stage, where="<here>")
    assert_one_line(err, "<here>: the controller of axis rx is unstable", "|z| = 1")
    check_lti_stable(stage, pole_tol=1e-5)


def test_check_lti_stable_names_the_unstable_closed_loop_and_mass():
    """Positive feedback on z, then the right controller on a 100x lighter y plant (its
    crossover moves near Nyquist): both refused, with the axis and the mass."""
    fs = 2000.0
    flipped = stabilising_sections(fs, NAPAS_MASSES[2])
    flipped[0, :3] *= -1.0
    stage = _stage_with(2, LTIAxisController.from_sos(flipped, fs, NAPAS_MASSES[2]))
    with pytest.raises(NapasError) as err:
        check_lti_stable(stage)
    assert_one_line(err, "check_lti_stable: axis z gives an unstable closed loop", "mass 9.4")
    good = _stage_with(0, LTIAxisController.from_sos(stabilising_sections(fs), fs, MASS))
    light = list(good.masses)
    light[1] = good.masses[1] / 100.0
    with pytest.raises(NapasError) as err:
        check_lti_stable(good, light, "<mismatch>")
    assert_one_line(err, "<mismatch>: axis y gives an unstable closed loop", "mass 0.094")
