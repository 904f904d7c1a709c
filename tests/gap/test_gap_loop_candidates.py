"""napas_gpt.gap.loop_candidates: the bases of the dynamic and sensor candidates against their
documented formulas, and against the twin's own loop effects (a least-squares fit of a
candidate's columns to the twin's force recovers the twin's constants)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
import torch
from gap_helpers import make_signals

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import LoopState
from napas_gpt.errors import NapasError
from napas_gpt.gap import loop_candidates as gap
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.terms import LoopSignals
from napas_gpt.twin import loop_effects as twin

FS = 2000.0
T = 400
Z = AXIS_NAMES.index("z")


def _signals(seed: int = 0) -> Signals:
    """A short log with distinct measured/reference velocities and a random command: a
    candidate that read the wrong signal would not match its formula."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) / FS
    q = np.zeros((T, 6))
    q[:, 0] = 0.03 + 0.01 * np.sin(2 * np.pi * 1.3 * t) + 1e-6 * rng.standard_normal(T)
    q[:, 1] = 0.06 + 0.02 * t + 4e-3 * np.cos(2 * np.pi * 0.7 * t)
    q[:, 2:] = 1e-6 * rng.standard_normal((T, 4))
    vel = 0.05 * rng.standard_normal((T, 6))
    f_cmd = rng.standard_normal((T, 6)) * np.array([3.0, 2.0, 40.0, 0.1, 0.2, 0.05])
    return make_signals(
        t,
        ref=q + 1e-4,
        ref_vel=vel + 1.0,  # never the velocity a candidate is fitted with
        q=q,
        f_cmd=f_cmd,
        vel=vel,
    )


@pytest.fixture(scope="module")
def signals() -> Signals:
    return _signals()


def _state(signals: Signals) -> LoopState:
    """The log's signals as a twin loop state (batch 1): true pose = measured pose."""

    def t(x):
        return torch.as_tensor(x, dtype=torch.float64)[None]

    return LoopState(
        t=torch.as_tensor(signals.t, dtype=torch.float64),
        position=t(signals.q),
        velocity=t(signals.velocity),
        acceleration=torch.zeros(1, T, 6, dtype=torch.float64),
        command=t(signals.f_cmd),
        ts=signals.ts,
    )


def _lstsq(columns: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float]:
    """Least squares of ``target`` (T, 6) on ``columns`` (T, 6, p) over every sample and axis;
    returns the parameters and the relative residual norm."""
    a = columns.reshape(-1, columns.shape[2])
    b = target.reshape(-1)
    theta, *_ = np.linalg.lstsq(a, b, rcond=None)
    return theta, float(np.linalg.norm(b - a @ theta) / np.linalg.norm(b))


# --------------------------------------------------------------------------------------
# Eddy damping
# --------------------------------------------------------------------------------------


def test_eddy_damping_columns_are_the_documented_drag_cubic_and_lift(signals):
    """F_a = -(c_a + c_3,a s^2) v_a, F_z += c_L s^2 with s^2 = v_x^2 + v_y^2 of the measured
    pose's velocity (``Signals.vel``), one column per parameter on its own axis."""
    cand = gap.EddyDamping()
    basis = cand.basis(signals, {})
    names = ["damping_x", "damping_y", "damping_z", "cubic_x", "cubic_y", "lift_z"]
    assert basis.names == names and basis.offset is None
    v = signals.vel
    s2 = v[:, 0] ** 2 + v[:, 1] ** 2
    expected = np.zeros((T, 6, 6))
    expected[:, 0, 0] = -v[:, 0]
    expected[:, 1, 1] = -v[:, 1]
    expected[:, 2, 2] = -v[:, 2]
    expected[:, 0, 3] = -s2 * v[:, 0]
    expected[:, 1, 4] = -s2 * v[:, 1]
    expected[:, 2, 5] = s2
    np.testing.assert_allclose(basis.columns, expected, rtol=1e-14, atol=0.0)


def test_eddy_damping_fit_recovers_the_twin_drag_damping_and_lift(signals):
    """The twin's thin-sheet model (c_z v_z damping, c_d drag, c_d / w lift) lies in the span:
    the fit is exact and returns the twin's constants with positive (dissipative) signs."""
    eff = twin.EddyDamping(damping=40.0, drag=20.0, characteristic_speed=2.0)
    force = eff(_state(signals))[0].numpy()
    cand = gap.EddyDamping()
    theta, rel = _lstsq(cand.basis(signals, {}).columns, force)
    assert rel < 1e-10
    params = cand.parameters(theta, {})
    assert params["damping_x"] == pytest.approx(20.0, rel=1e-8)
    assert params["damping_y"] == pytest.approx(20.0, rel=1e-8)
    assert params["damping_z"] == pytest.approx(40.0, rel=1e-8)
    assert params["lift_z"] == pytest.approx(20.0 / 2.0, rel=1e-8)
    assert abs(params["cubic_x"]) < 1e-6 and abs(params["cubic_y"]) < 1e-6


def test_eddy_damping_options_select_axes_cubic_and_lift(signals):
    """Cubic terms only on damped axes; no lift column without ``lift``; the physical sign
    constraints cover every damping and the lift, not the (either-sign) cubic drag."""
    only_z = gap.EddyDamping(axes=("z",), lift=False)  # cubic x, y dropped: not damped axes
    assert only_z.basis_names({}) == ["damping_z"]
    basis = only_z.basis(signals, {})
    assert basis.columns.shape == (T, 6, 1)
    assert np.array_equal(basis.columns[:, Z, 0], -signals.vel[:, Z])
    assert not np.any(np.delete(basis.columns, Z, axis=1))
    rz = gap.EddyDamping(axes=("x", "rz"), cubic=(), lift=True)
    assert rz.basis_names({}) == ["damping_x", "damping_rz", "lift_z"]
    full = gap.EddyDamping().basis_names({})
    assert set(full) - set(gap.EddyDamping.optional) <= set(gap.EddyDamping.nonnegative)
    assert not set(gap.EddyDamping.optional) & set(gap.EddyDamping.nonnegative)


# --------------------------------------------------------------------------------------
# Force crosstalk
# --------------------------------------------------------------------------------------


def test_force_crosstalk_columns_are_the_commanded_sources_on_the_targets(signals):
    """Column (t, s) is the commanded F_s on axis t, target-major order, zero elsewhere."""
    cand = gap.ForceCrosstalk(targets=("z", "rx"), sources=("x", "y"))
    basis = cand.basis(signals, {})
    assert basis.names == ["z_from_x", "z_from_y", "rx_from_x", "rx_from_y"]
    u = signals.f_cmd
    expected = np.zeros((T, 6, 4))
    expected[:, 2, 0], expected[:, 2, 1] = u[:, 0], u[:, 1]
    expected[:, 3, 2], expected[:, 3, 3] = u[:, 0], u[:, 1]
    assert np.array_equal(basis.columns, expected) and basis.offset is None


def test_force_crosstalk_fit_recovers_the_twin_gains(signals):
    """The twin's commutation leak F_z = k_x F_x,cmd + k_y F_y,cmd: the default candidate
    recovers k_x, k_y (dimensionless, with their signs)."""
    eff = twin.ForceCrosstalk(x_to_z=0.02, y_to_z=-0.015)
    force = eff(_state(signals))[0].numpy()
    cand = gap.ForceCrosstalk()
    theta, rel = _lstsq(cand.basis(signals, {}).columns, force)
    assert rel < 1e-12
    params = cand.parameters(theta, {})
    assert params == pytest.approx({"z_from_x": 0.02, "z_from_y": -0.015}, rel=1e-10)


def test_force_crosstalk_rejects_a_source_that_is_also_a_target():
    with pytest.raises(NapasError, match="targets and sources must differ"):
        gap.ForceCrosstalk(targets=("z",), sources=("x", "z"))


# --------------------------------------------------------------------------------------
# Actuator delay
# --------------------------------------------------------------------------------------


def test_actuator_delay_whole_samples_hold_the_first_command_and_mask_axes(signals):
    """tau = 3 Ts on x, z: offset u[k - 3] - u[k] (u[0] - u[k] before the record started),
    zero on the other axes; no free column (its gain is physically 1)."""
    cand = gap.ActuatorDelay(axes=("x", "z"))
    basis = cand.basis(signals, {"delay": 3.0 / FS})
    assert basis.columns.shape == (T, 6, 0) and basis.names == []
    u = signals.f_cmd
    late = np.concatenate([np.repeat(u[:1], 3, axis=0), u[:-3]])
    expected = np.zeros((T, 6))
    expected[:, [0, 2]] = (late - u)[:, [0, 2]]
    np.testing.assert_allclose(basis.offset, expected, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("delay", [1e-3, 0.7e-3, 2.3e-3])
def test_actuator_delay_offset_is_the_twin_delay_force(signals, delay):
    """The twin's late wrench minus the command, for whole and fractional delays [s]."""
    force = twin.ActuatorDelay(delay=delay)(_state(signals))[0].numpy()
    offset = gap.ActuatorDelay().basis(signals, {"delay": delay}).offset
    np.testing.assert_allclose(offset, force, rtol=0.0, atol=1e-12)


def test_actuator_delay_grid_search_finds_the_twin_delay(signals):
    """The documented search range (0 to 5 ms, 41 points): the grid point of least misfit
    to the twin's 1 ms delay force is 1 ms (the delay is found, not the range's edge)."""
    cand = gap.ActuatorDelay()
    assert cand.nonlinear_bounds() == {"delay": (0.0, 0.005)}
    grid = cand.nonlinear_grid("delay")
    assert len(grid) == 41 and grid[0] == 0.0 and grid[-1] == pytest.approx(0.005)
    force = twin.ActuatorDelay(delay=1e-3)(_state(signals))[0].numpy()
    misfit = [np.sum((force - cand.basis(signals, {"delay": d}).offset) ** 2) for d in grid]
    assert grid[int(np.argmin(misfit))] == pytest.approx(1e-3, abs=1e-12)
    assert min(misfit) < 1e-20 * np.sum(force**2)


def test_actuator_delay_range_and_history():
    """A custom range is the search bound; a negative delay is refused; the causal window
    covers the delayed sample and the one before it (floor(tau fs) + 2)."""
    assert gap.ActuatorDelay(delay_range=(1e-4, 2e-3)).nonlinear_bounds() == {"delay": (1e-4, 2e-3)}
    with pytest.raises(NapasError, match=">= 0 s"):
        gap.ActuatorDelay(delay_range=(-1e-3, 1e-3))
    with pytest.raises(NapasError, match="low < high"):
        gap.ActuatorDelay(delay_range=(2e-3, 1e-3))
    cand = gap.ActuatorDelay()
    assert cand.history_samples({"delay": 1.25e-3}, FS) == 4  # 2.5 samples: k-2, k-3 ... k
    assert cand.history_samples({"delay": 0.0}, FS) == 2


# --------------------------------------------------------------------------------------
# Gain error
# --------------------------------------------------------------------------------------


def test_gain_error_column_is_the_command_of_its_axes(signals):
    cand = gap.GainError(axes=("x", "z"))
    basis = cand.basis(signals, {})
    assert basis.names == ["gain_error_x", "gain_error_z"]
    expected = np.zeros((T, 6, 2))
    expected[:, 0, 0], expected[:, 2, 1] = signals.f_cmd[:, 0], signals.f_cmd[:, 2]
    assert np.array_equal(basis.columns, expected)
    assert gap.GainError().basis_names({}) == ["gain_error_z"]  # default: z only


@pytest.mark.parametrize("error, axes", [(0.01, ("z",)), (-0.02, ("x", "z"))])
def test_gain_error_fit_recovers_the_twin_error(signals, error, axes):
    """applied = (1 + eps) cmd: the fit returns eps on each axis (sign included)."""
    force = twin.GainError(error=error, axes=list(axes))(_state(signals))[0].numpy()
    cand = gap.GainError(axes=axes)
    theta, rel = _lstsq(cand.basis(signals, {}).columns, force)
    assert rel < 1e-12
    np.testing.assert_allclose(theta, error, rtol=1e-10)


# --------------------------------------------------------------------------------------
# Loop form on torch states
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cand, nl",
    [
        (gap.EddyDamping(axes=("x", "z", "rz"), cubic=("x",), lift=False), {}),
        (gap.ForceCrosstalk(targets=("z", "rx"), sources=("x", "y")), {}),
        (gap.ActuatorDelay(axes=("z", "ry")), {"delay": 1.6e-3}),
        (gap.GainError(axes=("x", "z")), {}),
    ],
    ids=["eddy", "crosstalk", "delay", "gain"],
)
def test_batched_torch_loop_basis_equals_the_numpy_basis_per_batch(cand, nl):
    """Non-default options on a (B, T, 6) torch state: each batch row is the numpy basis of
    that row's signals (the re-simulated term and the fitted one cannot drift apart)."""
    logs = [_signals(1), _signals(2)]
    tensors = LoopSignals(
        position=torch.as_tensor(np.stack([s.q for s in logs])),
        velocity=torch.as_tensor(np.stack([s.vel for s in logs])),
        command=torch.as_tensor(np.stack([s.f_cmd for s in logs])),
        fs=FS,
    )
    columns, offset = cand.loop_basis(tensors, nl)
    for b, s in enumerate(logs):
        ref = cand.basis(s, nl)
        np.testing.assert_allclose(columns[b].numpy(), ref.columns, rtol=1e-14, atol=0.0)
        if ref.offset is None:
            assert offset is None
        else:
            np.testing.assert_allclose(offset[b].numpy(), ref.offset, rtol=1e-14, atol=1e-15)


# --------------------------------------------------------------------------------------
# Sensor periodic error
# --------------------------------------------------------------------------------------


def test_sensor_error_columns_are_harmonics_of_the_measured_source_position(signals):
    """Without the source low-pass: cos/sin(2 pi h q_b / lambda) on the measured axis a,
    per pair and harmonic in the documented order; a measurement, not a force."""
    period = 316.4e-9
    cand = gap.SensorPeriodicError(
        pairs=(("z", "x"), ("rx", "y")), harmonics=2, source_lowpass_hz=0
    )
    assert (cand.kind, cand.enters, cand.exogenous) == ("sensor", "measurement", True)
    basis = cand.basis(signals, {})
    # Pair-major, then harmonic, then cos before sin.
    assert basis.names == [
        f"{f}_{h}_{a}_from_{b}"
        for a, b in (("z", "x"), ("rx", "y"))
        for h in (1, 2)
        for f in ("cos", "sin")
    ]
    expected = np.zeros((T, 6, 8))
    i = 0
    for a, b in ((2, 0), (3, 1)):
        for h in (1, 2):
            phase = 2 * np.pi * h * signals.q[:, b] / period
            expected[:, a, i], expected[:, a, i + 1] = np.cos(phase), np.sin(phase)
            i += 2
    np.testing.assert_allclose(basis.columns, expected, rtol=0.0, atol=1e-7)


def test_sensor_error_source_is_the_zero_phase_lowpassed_measured_position():
    """With ``source_lowpass_hz``: the phase comes from the measured source position through
    a 4th-order zero-phase Butterworth low-pass (computed here with scipy directly)."""
    sig = _signals(3)
    sig.q[:, 1] += 20e-9 * np.random.default_rng(4).standard_normal(T)  # sensor noise [m]
    period = 316.4e-9
    cand = gap.SensorPeriodicError(pairs=(("z", "y"),), period=period, harmonics=1)
    basis = cand.basis(sig, {})
    sos = scipy.signal.butter(4, 100.0, fs=FS, output="sos")
    source = scipy.signal.sosfiltfilt(sos, sig.q[:, 1], padtype="even")
    phase = 2 * np.pi * source / period
    np.testing.assert_allclose(basis.columns[:, 2, 0], np.cos(phase), atol=1e-9)
    np.testing.assert_allclose(basis.columns[:, 2, 1], np.sin(phase), atol=1e-9)
    raw = gap.SensorPeriodicError(pairs=(("z", "y"),), harmonics=1, source_lowpass_hz=0)
    assert np.max(np.abs(raw.basis(sig, {}).columns - basis.columns)) > 0.1  # the noise cut


def test_sensor_error_fit_recovers_the_twin_amplitude_and_phase(signals):
    """The twin's a sin(2 pi q_y / lambda + phi) on z [m]: cos_1 = a sin(phi),
    sin_1 = a cos(phi), amplitude_1 = a, and nothing in the second harmonic."""
    amplitude, phi = 5e-9, 0.4
    eff = twin.SensorPeriodicError(amplitude=amplitude, period=316.4e-9, phase=phi)
    error = eff(_state(signals))[0].numpy()
    cand = gap.SensorPeriodicError(pairs=(("z", "y"),), source_lowpass_hz=0)
    theta, rel = _lstsq(cand.basis(signals, {}).columns, error)
    assert rel < 1e-6
    params = cand.parameters(theta, {})
    assert params["cos_1_z_from_y"] == pytest.approx(amplitude * math.sin(phi), rel=1e-6)
    assert params["sin_1_z_from_y"] == pytest.approx(amplitude * math.cos(phi), rel=1e-6)
    assert params["amplitude_1_z_from_y"] == pytest.approx(amplitude, rel=1e-6)
    assert params["amplitude_2_z_from_y"] < 1e-6 * amplitude
    assert params["period"] == 316.4e-9


def test_sensor_error_period_is_fixed_or_searched_on_a_log_grid():
    """A known period is not searched; ``period: None`` searches ``period_range`` on a
    49-point geometric grid, and the searched value is reported."""
    fixed = gap.SensorPeriodicError()
    assert fixed.nonlinear_bounds() == {}
    searched = gap.SensorPeriodicError(period=None, period_range=(0.5e-3, 5e-3))
    assert searched.nonlinear_bounds() == {"period": (0.5e-3, 5e-3)}
    grid = searched.nonlinear_grid("period")
    assert len(grid) == 49
    np.testing.assert_allclose(grid[[0, -1]], [0.5e-3, 5e-3], rtol=1e-12)
    np.testing.assert_allclose(np.diff(np.log(grid)), math.log(10.0) / 48, rtol=1e-9)
    theta = np.array([3e-9, 4e-9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    params = searched.parameters(theta, {"period": 1.5e-3})
    assert params["period"] == 1.5e-3
    assert params["amplitude_1_z_from_x"] == pytest.approx(5e-9, rel=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pairs": ()}, "must not be empty"),
        ({"pairs": (("z",),)}, r"\[\[measured_axis, source_axis\]"),
        ({"period": 0.0}, "must be > 0 m"),
        ({"period": None, "period_range": (0.0, 1e-3)}, "must be > 0 m"),
        ({"harmonics": 0}, "harmonics must be >= 1"),
    ],
)
def test_sensor_error_bad_settings(kwargs, match):
    with pytest.raises(NapasError, match=match):
        gap.SensorPeriodicError(**kwargs)


def test_sensor_error_names_an_unknown_axis_in_a_pair():
    """A misspelt axis in a well-formed pair is reported as such, like every other
    candidate's axes (``gain_error: axes: [w]`` -> "unknown axis 'w'")."""
    with pytest.raises(NapasError, match="unknown axis 'w'"):
        gap.SensorPeriodicError(pairs=(("z", "w"),))
