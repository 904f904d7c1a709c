"""napas_gpt.twin.misspecified_effects: each effect's physics in the closed loop (default
9.5 Hz controller, a ~1.3 s diagonal move), stability, seeded reproducibility, one-line
errors; and the mass-error recipe (no plug-in: the twin's mass differs from the design's)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.signal
import torch

from napas_gpt.constants import GRAVITY, NAPAS_MASS
from napas_gpt.effects import LoopState
from napas_gpt.errors import NapasError
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.solver import LoopOptions
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.testing import validation_move
from napas_gpt.twin.loop_effects import SensorPeriodicError
from napas_gpt.twin.misspecified_effects import (
    AmplifierLag,
    ColouredSensorNoise,
    CrossAxisCrosstalk,
    EncoderPeriodicError,
    FlexibleMode,
    PositionDependentForce,
    QuadraticDrag,
    SlowForceDrift,
)
from napas_gpt.twin.plant import Twin

pytestmark = pytest.mark.usefixtures("single_thread")

FS = 2000.0
TS = 1.0 / FS
X, Y, Z = 0, 1, 2
ALL = (
    QuadraticDrag,
    AmplifierLag,
    CrossAxisCrosstalk,
    EncoderPeriodicError,
    SlowForceDrift,
    PositionDependentForce,
    FlexibleMode,
    ColouredSensorNoise,
)


@pytest.fixture(scope="module")
def move():
    """25 mm +x, 15 mm +y at up to 50 mm/s (the validation speeds), ~1.3 s."""
    return validation_move([[0.02, 0.02], [0.045, 0.035]], TS, lead_in=0.2, lead_out=0.4)


@pytest.fixture(scope="module")
def light(light_twin):
    return light_twin


def _run(light, controller, move, effects=(), noise=False, seed=0, **kw):
    plant = plant_from_twin(light, effects=list(effects), noise=noise)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no dense fallback: the fixed point contracts
        result = simulate(move, controller, plant, seed=seed, **kw)
    assert bool(torch.isfinite(result.q).all() and torch.isfinite(result.q_meas).all())
    return result


@pytest.fixture(scope="module")
def quiet(light, controller, move):
    return _run(light, controller, move)


@pytest.fixture(scope="module")
def noisy(light, controller, move):
    return _run(light, controller, move, noise=True)


def _command(result):
    return (result.f_fb + result.f_ff)[0].numpy()


def _velocity(result, masses=NAPAS_MASS):
    """True velocity from the exact ZOH step: v[k] = dq/Ts - Ts/(2m) F[k] (x, y; k < T-1)."""
    q = result.q[0].numpy()
    force = _command(result) + result.f_effects[0].numpy()
    return np.diff(q, axis=0) / TS - TS / (2 * masses) * force[:-1]


def _state(result, **fields):
    q = result.q
    values = {
        "t": torch.as_tensor(result.t),
        "position": q,
        "velocity": torch.zeros_like(q),
        "acceleration": torch.zeros_like(q),
        "command": result.f_fb + result.f_ff,
        "ts": TS,
    }
    values.update(fields)
    return LoopState(**values)


def rms(x, axis=None):
    return np.sqrt(np.mean(np.square(x), axis=axis))


def test_quadratic_drag_is_minus_c2_speed_times_velocity(light, controller, move, quiet):
    at_50mm_s = _state(
        quiet, velocity=torch.zeros_like(quiet.q).index_fill(-1, torch.tensor([X]), 0.05)
    )
    # The default: 1 N at 50 mm/s, the library eddy default's drag there (20 N s/m).
    assert float(QuadraticDrag().force(at_50mm_s)[0, 0, X]) == pytest.approx(-1.0)
    result = _run(light, controller, move, [QuadraticDrag()])
    v = _velocity(result)
    speed = np.hypot(v[:, X], v[:, Y])
    f = result.f_effects[0].numpy()[:-1]
    np.testing.assert_allclose(f[:, X], -400.0 * speed * v[:, X], atol=1e-9)
    np.testing.assert_allclose(f[:, Y], -400.0 * speed * v[:, Y], atol=1e-9)
    assert np.all(f[:, 2:] == 0) and rms(f[:, X]) > 0.2
    # The drag opposes the +x, +y motion: the stage lags, e > 0 at constant velocity.
    change = (result.error - quiet.error)[0].numpy()
    cv = move.constant_velocity
    assert change[cv, X].mean() > 1e-6 and change[cv, Y].mean() > 1e-6
    # |v| v has a zero (not NaN) slope at rest.
    v0 = torch.zeros(1, 3, 6, dtype=torch.float64, requires_grad=True)
    QuadraticDrag(z_coefficient=5.0).force(_state(quiet, velocity=v0)).sum().backward()
    assert torch.equal(v0.grad, torch.zeros_like(v0))


def test_amplifier_lag_equals_the_exact_lfilter_of_the_command(light, controller, move, quiet):
    lag = AmplifierLag()
    result = _run(light, controller, move, [lag])
    u = _command(result)
    a = math.exp(-TS / 4e-4)
    beta = 4e-4 / TS * (1 - a)
    b_coef, a_coef = [1 - beta, beta - a], [1.0, -a]
    zi = scipy.signal.lfilter_zi(b_coef, a_coef)[:, None] * u[0]  # rested at u[0] before
    expected = scipy.signal.lfilter(b_coef, a_coef, u, axis=0, zi=zi)[0] - u
    np.testing.assert_allclose(result.f_effects[0].numpy(), expected, atol=1e-10)
    # The DC gain is 1: the 92 N weight command is not disturbed; the m a pulses are.
    assert abs(result.f_effects[0, 0, Z]) < 1e-12 and rms(expected[:, X]) > 1e-3
    assert float((result.error - quiet.error)[0, :, X].abs().max()) > 1e-7
    # tau is differentiable through the analytic kernel; tau = 0 is no lag.
    lag.trainable("time_constant")
    lag.force(_state(quiet)).pow(2).sum().backward()
    assert math.isfinite(float(lag.time_constant.grad)) and float(lag.time_constant.grad) != 0
    assert torch.all(AmplifierLag(time_constant=0.0).force(_state(quiet)) == 0)


def test_cross_axis_crosstalk_follows_the_magnet_phase(light, controller, move, quiet):
    effect = CrossAxisCrosstalk(phase_y=0.4)
    result = _run(light, controller, move, [effect])
    q, u = result.q[0].numpy(), _command(result)
    k = 2 * np.pi / 0.027
    expected = 0.01 * (u[:, X] * np.cos(k * q[:, X]) + u[:, Y] * np.cos(k * q[:, Y] + 0.4))
    f = result.f_effects[0].numpy()
    np.testing.assert_allclose(f[:, Z], expected, atol=1e-12)
    assert np.all(f[:, [0, 1, 3, 4, 5]] == 0)
    change = (result.error - quiet.error)[0].numpy()
    assert rms(change[:, Z]) > 1e-7 and np.all(change[:, [X, Y]] == 0)


def test_encoder_periodic_error_has_two_harmonics_of_2um(light, controller, move, quiet):
    result = _run(light, controller, move, [EncoderPeriodicError()])
    y = result.q[0, :, Y].numpy()
    phase = 2 * np.pi * y / 2e-6
    expected = 5e-9 * np.sin(phase) + 2e-9 * np.sin(2 * phase)
    np.testing.assert_allclose(result.measurement_error[0, :, Z].numpy(), expected, atol=1e-15)
    assert np.all(result.measurement_error[0].numpy()[:, [0, 1, 3, 4, 5]] == 0)
    change = (result.error - quiet.error)[0].numpy()
    assert 1e-9 < rms(change[:, Z]) < 7e-9  # sampled far above Nyquist: like extra noise
    # The library's class keeps its 316.4 nm default; this one is no harmonic of it.
    assert SensorPeriodicError().period == 316.4e-9
    assert 2e-6 / 316.4e-9 not in (1.0, 0.5) and abs(2e-6 / 316.4e-9 % 1) > 0.1


def test_slow_force_drift_is_held_by_the_integrator(light, controller, move, quiet):
    result = _run(light, controller, move, [SlowForceDrift(amplitude=0.04, time_constant=0.5)])
    drift = 0.04 * (1 - np.exp(-move.t / 0.5))
    np.testing.assert_allclose(result.f_effects[0, :, Z].numpy(), drift, atol=1e-15)
    d_fb = (result.f_fb - quiet.f_fb)[0, :, Z].numpy()
    # The 9.5 Hz loop is far faster than the drift: the feedback takes it over.
    assert d_fb[-1] == pytest.approx(-drift[-1], rel=0.02)
    assert np.all((result.f_fb - quiet.f_fb)[0, :, [0, 1]].numpy() == 0)


def test_position_dependent_force_is_a_spring_to_the_centre(light, controller, move, quiet):
    effect = PositionDependentForce(bump_amplitude=0.05)
    result = _run(light, controller, move, [effect])
    q, f = result.q[0].numpy(), result.f_effects[0].numpy()
    np.testing.assert_allclose(f[:, X], -10.0 * (q[:, X] - 0.055), atol=1e-15)
    np.testing.assert_allclose(f[:, Y], -10.0 * (q[:, Y] - 0.055), atol=1e-15)
    r2 = (q[:, X] - 0.035) ** 2 + (q[:, Y] - 0.035) ** 2
    np.testing.assert_allclose(f[:, Z], 0.05 * np.exp(-r2 / (2 * 0.01**2)), atol=1e-15)
    # Settled at the end: the feedback holds the spring (0.1 N at 10 mm from the centre x).
    d_fb = (result.f_fb - quiet.f_fb)[0, -1].numpy()
    assert d_fb[X] == pytest.approx(10.0 * (0.045 - 0.055), rel=0.01)
    assert d_fb[Y] == pytest.approx(10.0 * (0.035 - 0.055), rel=0.01)


def test_flexible_mode_is_the_exact_zoh_filter_of_past_commands(light, controller, move, quiet):
    mode = FlexibleMode()
    result = _run(light, controller, move, [mode])
    assert result.info["method"] == "fixed_point"
    w = 2 * np.pi * 40.0
    num, den, _ = scipy.signal.cont2discrete(([1 / 100.0], [1, 2 * 0.02 * w, w * w]), TS)
    num, den = np.ravel(num), np.ravel(den)
    assert abs(num[0]) < 1e-18  # strictly proper: no use of the current command
    u = _command(result)[:, X]
    zi = scipy.signal.lfilter_zi(num, den) * u[0]
    expected = scipy.signal.lfilter(num, den, u, zi=zi)[0]
    # 1e-13 m: lfilter's recursion (poles near z = 1) errs by ~3e-14 m here; the effect's
    # analytic-kernel convolution agrees with a 40-digit one to 1e-21 m.
    np.testing.assert_allclose(result.measurement_error[0, :, X].numpy(), expected, atol=1e-13)
    assert float(mode.static_compliance()) == pytest.approx(1 / (100.0 * w * w))
    fitted = FlexibleMode()
    params = fitted.trainable("frequency", "damping", "modal_mass")
    fitted.measurement_error(_state(quiet)).pow(2).sum().backward()
    assert all(math.isfinite(float(p.grad)) and float(p.grad) != 0 for p in params)
    # Causal: a command change at sample k leaves the readings up to k alone, and the
    # current command (NaN in the dense loop's sensor state) is never read.
    state = _state(quiet)
    command = state.command.clone()
    command[:, 500:] += 3.0
    perturbed = mode.measurement_error(_state(quiet, command=command))[0]
    reading = mode.measurement_error(state)[0]
    torch.testing.assert_close(perturbed[:501], reading[:501], atol=1e-19, rtol=0)
    assert float((perturbed[501:] - reading[501:]).abs().max()) > 1e-8
    command[:, -1] = float("nan")
    assert bool(torch.isfinite(mode.measurement_error(_state(quiet, command=command))).all())
    command[:, 0] = float("nan")  # the dense loop's first sample: no earlier command
    with pytest.raises(NapasError, match="flexible_mode: no finite command before the first"):
        mode.measurement_error(_state(quiet, command=command))
    # The window the dense loop would give (history_samples, rested before) agrees.
    n = len(move)
    h = min(mode.history_samples(TS), n)
    window = _state(
        quiet,
        t=state.t[n - h :],
        position=quiet.q[:, n - h :],
        velocity=state.velocity[:, n - h :],
        acceleration=state.velocity[:, n - h :],
        command=state.command[:, n - h :],
    )
    full = mode.measurement_error(state)[0, -1, X]
    assert float(mode.measurement_error(window)[0, -1, X]) == pytest.approx(float(full), abs=1e-16)


def test_flexible_mode_shows_at_its_frequency_and_stays_stable(light, controller, move, noisy):
    # The white sensor noise excites the loop broadband: the mode's resonance is where the
    # measured error's spectrum grows most (closed loop: 40.3 Hz, zeta 0.017).
    result = _run(light, controller, move, [FlexibleMode()], noise=True)
    f, with_mode = scipy.signal.welch(result.error[0, :, X].numpy(), FS, nperseg=1024)
    _, without = scipy.signal.welch(noisy.error[0, :, X].numpy(), FS, nperseg=1024)
    band = (f > 15) & (f < 300)
    peak = f[band][np.argmax(with_mode[band] / without[band])]
    assert 36.0 < peak < 45.0
    assert float(result.error[0, :, X].abs().max()) < 2 * float(noisy.error[0, :, X].abs().max())


def test_coloured_noise_is_pink_with_the_given_rms(light, controller, move, noisy):
    effect = ColouredSensorNoise(seed=3)
    n = 2**20  # ~9 min at 2 kHz: enough periods of the 0.1 Hz corner
    unit = effect.unit_noise(0, n, TS)[:, 0]
    assert 3e-9 * rms(unit) == pytest.approx(3e-9, rel=0.15)
    f, psd = scipy.signal.welch(unit, FS, nperseg=2**16)
    band = (f > 0.3) & (f < 30)
    slope = np.polyfit(np.log(f[band]), np.log(psd[band]), 1)[0]
    assert -1.25 < slope < -0.75  # 1/f between the corners
    high = (f > 150) & (f < 400)  # (flatter towards Nyquist: the sampled AR(1) spectrum)
    assert np.polyfit(np.log(f[high]), np.log(psd[high]), 1)[0] < -1.4  # ~1/f^2 above 100 Hz
    # Seeded: the same seed, the same run; another seed, another one; per batch element.
    runs = [
        _run(light, controller, move, [ColouredSensorNoise(seed=s)], noise=True) for s in (3, 3, 4)
    ]
    assert torch.equal(runs[0].q_meas, runs[1].q_meas)
    assert not torch.equal(runs[0].q_meas, runs[2].q_meas)
    error = runs[0].measurement_error[0].numpy()
    assert np.all(error[:, 3:] == 0) and 0.3e-9 < rms(error[:, X]) < 10e-9
    state = _state(noisy, position=noisy.q.expand(2, -1, -1))
    two = ColouredSensorNoise(seed=3).measurement_error(state)
    assert not torch.equal(two[0], two[1])
    shared = ColouredSensorNoise(seed=3, shared=True).measurement_error(state)
    assert torch.equal(shared[0], shared[1]) and torch.equal(shared[0], two[0])
    # A sub-window (as the dense loop passes it) sees the same samples.
    sub = ColouredSensorNoise(seed=3).measurement_error(
        _state(noisy, t=torch.as_tensor(noisy.t[100:200]), position=noisy.q[:, 100:200])
    )
    assert torch.equal(sub[0], two[0, 100:200])


def test_fixed_point_equals_dense_loop(light, controller):
    short = validation_move([[0.03, 0.03], [0.034, 0.033]], TS, lead_in=0.02)
    effects = [
        QuadraticDrag(),
        AmplifierLag(),
        CrossAxisCrosstalk(),
        SlowForceDrift(time_constant=0.1),
        PositionDependentForce(bump_amplitude=0.05),
        EncoderPeriodicError(),
        ColouredSensorNoise(),
    ]
    plant = plant_from_twin(light, effects=effects, noise=False)
    fixed = simulate(short, controller, plant)
    dense = simulate(short, controller, plant, options=LoopOptions(method="dense"))
    assert fixed.info["method"] == "fixed_point"
    torch.testing.assert_close(fixed.q, dense.q, atol=1e-11, rtol=0)
    torch.testing.assert_close(fixed.q_meas, dense.q_meas, atol=1e-11, rtol=0)


def test_flexible_mode_in_the_dense_loop_is_a_clear_error(light, controller, move):
    plant = plant_from_twin(light, effects=[FlexibleMode()], noise=False)
    with pytest.raises(NapasError, match="flexible_mode: no finite command"):
        simulate(move, controller, plant, options=LoopOptions(method="dense"))


def test_mass_error_recipe(light, controller, move):
    """A "real" plant 3 % heavier than the design: the twin's mass, default controller.

    simulate's rigid-body feedforward uses the controller's design masses (9.4 kg), the
    plant the twin's: the feedback makes up dm (a + g e_z)."""
    heavy = Twin(effects={}, mass=1.03 * NAPAS_MASS)
    result = _run(heavy, controller, move)
    _run(Twin(effects={}), controller, move)  # the nominal twin runs as well
    dm = 0.03 * NAPAS_MASS
    assert controller.masses[0] == NAPAS_MASS
    assert result.meta["twin_ground_truth"]["mass"] == pytest.approx(1.03 * NAPAS_MASS)
    acc = move.acc
    np.testing.assert_allclose(result.f_ff[0, :, X].numpy(), NAPAS_MASS * acc[:, 0], atol=1e-12)
    # z: the integrator holds the missing weight dm g from the first sample (equilibrium).
    np.testing.assert_allclose(result.f_fb[0, :, Z].numpy(), dm * GRAVITY, rtol=1e-9)
    # x, y: the feedforward residual dm a_ref, delivered by the 9.5 Hz loop (low-passed).
    for axis in (X, Y):
        fb = result.f_fb[0, :, axis].numpy()
        wanted = dm * acc[:, axis]
        sos = scipy.signal.butter(2, 5.0, fs=FS, output="sos")
        fb_lp, wanted_lp = (scipy.signal.sosfiltfilt(sos, s) for s in (fb, wanted))
        slope = np.dot(fb_lp, wanted_lp) / np.dot(wanted_lp, wanted_lp)
        assert slope == pytest.approx(1.0, abs=0.15)
        assert np.corrcoef(fb_lp, wanted_lp)[0, 1] > 0.95


def test_switches_and_registry(quiet):
    state = _state(quiet, velocity=quiet.q * 0 + 0.01)
    for cls in ALL:
        on = cls()(state)
        assert torch.all(cls(enabled=False)(state) == 0) and torch.any(on != 0), cls.__name__
        torch.testing.assert_close(cls(scale=2.0)(state), 2 * on)
    from napas_gpt.twin.config import TWIN_EFFECTS

    names = {cls.name for cls in ALL}
    assert len(names) == 8 and not names & set(TWIN_EFFECTS)  # not in the twin's config


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: QuadraticDrag(coefficient=-1.0), "coefficient"),
        (lambda: QuadraticDrag(z_coefficient=float("nan")), "z_coefficient"),
        (lambda: AmplifierLag(time_constant=-1e-3), "time_constant"),
        (lambda: AmplifierLag(axes="w"), "unknown axis"),
        (lambda: CrossAxisCrosstalk(pitch=0.0), "pitch"),
        (lambda: CrossAxisCrosstalk(gain="big"), "gain"),
        (lambda: EncoderPeriodicError(period=0.0), "period"),
        (lambda: EncoderPeriodicError(second_harmonic=float("inf")), "second_harmonic"),
        (lambda: SlowForceDrift(time_constant=0.0), "time_constant"),
        (lambda: SlowForceDrift(axis="all"), "one axis"),
        (lambda: PositionDependentForce(bump_width=0.0), "bump_width"),
        (lambda: PositionDependentForce(bump_center=(0.1,)), "bump_center"),
        (lambda: FlexibleMode(damping=1.5), "damping"),
        (lambda: FlexibleMode(frequency=-40.0), "frequency"),
        (lambda: FlexibleMode(modal_mass=0.0), "modal_mass"),
        (lambda: FlexibleMode(source_axis="q"), "unknown axis"),
        (lambda: ColouredSensorNoise(rms=-1e-9), "rms"),
        (lambda: ColouredSensorNoise(corner_frequencies=[]), "corner_frequencies"),
        (lambda: ColouredSensorNoise(corner_frequencies=[1.0, -2.0]), "corner_frequencies"),
        (lambda: ColouredSensorNoise(seed=-1), "seed"),
    ],
)
def test_bad_arguments_give_one_line_errors(make, words):
    with pytest.raises(NapasError) as err:
        make()
    message = str(err.value)
    assert words in message and "\n" not in message and message.startswith("effect ")


def test_coloured_noise_refuses_negative_times(quiet):
    state = _state(quiet, t=torch.as_tensor(quiet.t) - 1.0)
    with pytest.raises(NapasError, match="coloured_sensor_noise: sample times must be >= 0"):
        ColouredSensorNoise().measurement_error(state)
