"""Tests of the 6-DOF closed loop (napas_gpt.sim.loop) and the plant effects (sim.plant).

(a) the lifted / fixed-point loop equals python-control's forced_response on the same LTI
    loop; (b) batched closed-loop settling reproduces the quasi-static grid experiment;
(c) the fixed point equals the dense per-step loop; (d) each dynamic / sensor effect
    changes the error in the expected direction and size; (e) bad input; plus replay.
"""

from __future__ import annotations

import copy
import json

import control
import numpy as np
import pytest
import torch

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import load_log, save_log
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import design_controller
from napas_gpt.sim.feedforward import load_feedforward_predictor
from napas_gpt.sim.lifted import LiftedLoop, closed_loop_matrices
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.reference import Reference
from napas_gpt.sim.replay import replay
from napas_gpt.sim.solver import LoopOptions
from napas_gpt.sim.trajectory import fourth_order_profile, xy_path
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.loop_effects import (
    ActuatorDelay,
    EddyDamping,
    ForceCrosstalk,
    GainError,
    SensorPeriodicError,
)
from napas_gpt.twin.plant import AirMountDrift, Sensors, Twin

FS = 2000.0
TS = 1.0 / FS


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    """The loop's torch ops are small: on a shared 2-core machine intra-op threads only add
    contention (10x slower under load). Restored after the module."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def controller():
    return design_controller(9.5, FS)


@pytest.fixture(scope="module")
def short_move():
    """20 mm +y at 20 mm/s (~1.9 s): motion, constant velocity and settling."""
    return xy_path(
        [[0.03, 0.02], [0.03, 0.04]], 0.02, 0.2, 5.0, 200.0, TS, lead_in=0.2, lead_out=0.5
    )


@pytest.fixture(scope="module")
def light_twin(twin):
    """The twin without its expensive random-field effect (the dense loop calls F_dist per step)."""
    light = copy.deepcopy(twin)
    light.effects["magnet_inconsistency"].enabled = False
    return light


def python_control_z(controller, mass, times, setpoint, force):
    """z position from python-control: P_d and C_d in feedback, zero initial state."""
    a, b, c, d = controller["z"].state_space()
    plant = control.ss(
        [[1.0, TS], [0.0, 1.0]], [[TS**2 / (2 * mass)], [TS / mass]], [[1, 0]], 0, TS
    )
    feedback = control.ss(a, b, c, d, TS)
    from_setpoint = control.feedback(plant * feedback, 1)
    from_force = control.feedback(plant, feedback)
    q = control.forced_response(from_setpoint, times, setpoint).outputs
    return q + control.forced_response(from_force, times, force).outputs


# ----------------------------------------------------------------------------- (a)
def test_matches_python_control_forced_response(controller):
    """No effects, no noise: z error equals forced_response of the same LTI loop (1e-9 rel)."""
    profile = fourth_order_profile(1e-3, 0.01, 0.5, 20.0, 1000.0, TS)
    _, z, vz, az, _, _, _ = profile.sample()
    n = len(z) + 2000
    pos = np.zeros((n, 6))
    pos[:, :2] = (0.05, 0.04)
    pos[: len(z), 2], pos[len(z) :, 2] = z, z[-1]
    vel, acc = np.zeros_like(pos), np.zeros_like(pos)
    vel[: len(z), 2], acc[: len(z), 2] = vz, az
    reference = Reference(
        t=np.arange(n) * TS,
        pos=pos,
        vel=vel,
        acc=acc,
        ts=TS,
        constant_velocity=np.zeros(n, dtype=bool),
        phase=np.zeros(n, dtype=np.int8),
    )
    force = np.zeros((n, 6))
    force[:, 2] = 0.8 * np.sin(2 * np.pi * 3.0 * reference.t)  # an exogenous z force [N]
    plant = RigidBodyPlant(masses=NAPAS_MASSES, gravity=9.81)
    # Without rigid-body feedforward z sags under gravity until the integrator catches up.
    result = simulate(
        reference,
        controller,
        plant,
        rigid_body=False,
        force_disturbance=force,
        options=LoopOptions(initial_state="rest"),
    )
    q_pc = (
        python_control_z(
            controller,
            NAPAS_MASSES[2],
            reference.t,
            pos[:, 2] - pos[0, 2],
            force[:, 2] - NAPAS_MASSES[2] * 9.81,
        )
        + pos[0, 2]
    )
    error_pc = pos[:, 2] - q_pc
    error = result.error[0, :, 2].numpy()
    assert np.abs(error_pc).max() > 1e-4  # a real transient, not a trivial zero
    assert np.max(np.abs(error - error_pc)) <= 1e-9 * np.max(np.abs(error_pc))


def test_lifted_filter_is_as_accurate_as_the_recursion(controller):
    """cm-scale setpoint, N-scale force: the lifted modal filter vs a long-double recursion."""
    a, b, c, d = (m[2] for m in closed_loop_matrices(controller, NAPAS_MASSES))
    n = 6000
    rng = np.random.default_rng(0)
    k = np.arange(n)
    setpoint = 0.03 + 0.02 * np.sin(k / 3000.0) + 1e-9 * rng.standard_normal(n)
    force = 3.0 * np.sin(2 * np.pi * 0.5 * k * TS) + 0.5 * rng.standard_normal(n)
    x = np.array([setpoint[0], 0, 0, 0, 0, 0], dtype=np.longdouble)
    a_l, b_l, c_l, d_l = (m.astype(np.longdouble) for m in (a, b, c, d))
    exact = np.empty((n, 3), dtype=np.longdouble)
    for i in range(n):
        u = np.array([setpoint[i], force[i]], dtype=np.longdouble)
        exact[i] = c_l @ x + d_l @ u
        x = a_l @ x + b_l @ u
    error_exact = (setpoint - exact[:, 0]).astype(np.float64)
    for block_length in (1, 32, 100):
        loop = LiftedLoop(controller, NAPAS_MASSES, block_length)
        y = loop.run(
            torch.as_tensor(setpoint).reshape(1, n, 1),
            torch.as_tensor(force).reshape(1, n, 1),
            torch.tensor([2]),
            "rest",
            torch.tensor([[setpoint[0]]], dtype=torch.float64),
        )[0, :, 0].numpy()
        assert np.abs((setpoint - y[:, 0]) - error_exact).max() < 1e-13
        assert np.abs(y[:, 2] - exact[:, 2].astype(np.float64)).max() < 1e-9 * 10


# ----------------------------------------------------------------------------- (b)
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


# ----------------------------------------------------------------------------- (c)
def test_fixed_point_equals_dense_loop(light_twin, controller):
    """All five effects on, noise on: fixed point == per-step loop within 1e-10 m."""
    move = xy_path([[0.03, 0.02], [0.033, 0.024]], 0.03, 0.6, 20.0, 1000.0, TS, lead_in=0.02)
    effects = [
        EddyDamping(characteristic_speed=0.05),
        ForceCrosstalk(),
        ActuatorDelay(delay=7e-4),
        GainError(error=0.05, axes=["z", "x"]),
        SensorPeriodicError(source_axis="y"),
    ]
    plant = plant_from_twin(light_twin, effects=effects)
    fast = simulate(move, controller, plant, seed=4)
    dense = simulate(move, controller, plant, seed=4, options=LoopOptions(method="dense"))
    assert fast.info["method"] == "fixed_point" and fast.info["passes"] > 2
    assert float((fast.q - dense.q).abs().max()) < 1e-10
    assert float((fast.f_fb - dense.f_fb).abs().max()) < 1e-6
    assert float((fast.error - dense.error).abs()[..., 2].max()) < 1e-10


# ----------------------------------------------------------------------------- (d)
@pytest.fixture(scope="module")
def baseline(twin, controller, short_move):
    plant = plant_from_twin(twin)
    quiet = plant_from_twin(twin, noise=False)
    base = simulate(short_move, controller, plant, seed=0)
    noise = (base.error - simulate(short_move, controller, quiet, seed=0).error)[0, :, 2]
    return base, float(noise.pow(2).mean().sqrt())


def _change(twin, controller, short_move, baseline, effect):
    base, noise = baseline
    result = simulate(short_move, controller, plant_from_twin(twin, effects=[effect]))
    return result, (result.error - base.error)[0].numpy(), noise


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_noise_level(baseline):
    assert 3e-9 < baseline[1] < 8e-9  # 5 nm interferometer noise, slightly shaped by the loop


def test_gain_error_scales_the_disturbance_rejection(twin, controller, short_move, baseline):
    # With (1 + eps) on z the loop rejects F_dist with (1 + eps) times the gain: the slow
    # z error shrinks by ~1 / (1 + eps).
    result, change, noise = _change(twin, controller, short_move, baseline, GainError(error=0.01))
    base = baseline[0].error[0, :, 2].numpy()
    assert rms(result.error[0, :, 2].numpy()) / rms(base) == pytest.approx(1 / 1.01, abs=1e-3)
    assert rms(change[:, 2]) > 10 * noise


def test_force_crosstalk_pushes_z_with_the_y_force(twin, controller, short_move, baseline):
    crosstalk = ForceCrosstalk(x_to_z=0.0, y_to_z=-0.015)
    result, change, noise = _change(twin, controller, short_move, baseline, crosstalk)
    assert rms(change[:, 2]) > 10 * noise
    # Accelerating +y commands F_y > 0, so F_z = -0.015 F_y < 0 pushes z down: e_z = r - q > 0.
    accel = np.nonzero(short_move.acc[:, 1] > 0)[0]
    window = slice(accel[0], accel[-1] + 1)
    assert change[window, 2].mean() > 0


def test_eddy_damping_lift_and_drag(twin, controller, short_move, baseline):
    cv = short_move.constant_velocity
    lift_only = EddyDamping(damping=0.0, in_plane_drag=False, characteristic_speed=0.05)
    _, change, noise = _change(twin, controller, short_move, baseline, lift_only)
    # Lift c_d v^2 / w = 20 * 0.02^2 / 0.05 = 0.16 N up during the scan: z rises, e_z < 0.
    assert change[cv, 2].mean() < 0 and rms(change[:, 2]) > 10 * noise
    drag = EddyDamping(damping=0.0, characteristic_speed=1e9)  # drag only
    _, change, _ = _change(twin, controller, short_move, baseline, drag)
    # The drag -c_d v_y opposes +y motion: y lags, e_y > 0; via F_dist(x, y) z changes too.
    assert change[cv, 1].mean() > 0 and rms(change[:, 2]) > 10 * noise


def test_actuator_delay_lags_the_feedforward(twin, controller, short_move, baseline):
    _, change, noise = _change(twin, controller, short_move, baseline, ActuatorDelay())
    # The delayed m a force arrives late: y lags when the jerk is positive.
    assert np.corrcoef(change[:, 1], short_move.jerk[:, 1])[0, 1] > 0.3
    assert rms(change[:, 2]) > 3 * noise


def test_sensor_periodic_error_adds_to_the_measurement(twin, controller, short_move, baseline):
    effect = SensorPeriodicError(amplitude=5e-9)
    result, change, noise = _change(twin, controller, short_move, baseline, effect)
    # a sin(.) sampled far above Nyquist: ~a/sqrt(2) rms on the measured z error.
    assert rms(change[:, 2]) == pytest.approx(5e-9 / np.sqrt(2), rel=0.3)
    assert float(result.measurement_error[0, :, 2].abs().max()) <= 5e-9 * (1 + 1e-12)
    assert np.all(change[:, [0, 1, 3, 4, 5]] == 0)


def test_effects_are_off_when_disabled_or_scaled_to_zero(twin, controller, short_move, baseline):
    for effect in (GainError(enabled=False), ForceCrosstalk(scale=0.0)):
        _, change, _ = _change(twin, controller, short_move, baseline, effect)
        assert np.all(change == 0)


def test_effects_from_twin_config(twin_cfg, controller, short_move):
    """Loop effects are twin.effects entries (conf/twin/napas.yaml, off): switched on, they act."""
    from omegaconf import OmegaConf

    from napas_gpt.twin.plant import build_twin

    assert twin_cfg.effects.gain_error.enabled is False
    cfg = OmegaConf.merge(twin_cfg, {"effects": {"gain_error": {"enabled": True, "error": 0.02}}})
    twin = build_twin(cfg)
    plant = plant_from_twin(twin)
    assert [e.name for e in plant.dynamic_effects] == ["gain_error"]
    truth = twin.ground_truth()["gain_error"]
    assert truth["kind"] == "dynamic" and truth["error"] == 0.02
    json.dumps(simulate(short_move, controller, twin).to_log().meta)


# ----------------------------------------------------------------------------- replay
def test_replay_reproduces_a_log_and_is_differentiable(twin, controller, short_move, tmp_path):
    quiet = plant_from_twin(twin, noise=False)
    logged = simulate(short_move, controller, quiet, seed=2)
    path = save_log(logged.to_log({"note": "test"}), tmp_path / "log.npz")
    log = load_log(path)
    assert log.meta["twin_ground_truth"]["effects"]["magnet_pitch_ripple"]["enabled"]
    model = RigidBodyPlant.nominal(static_model=twin.static_disturbance)
    again = replay(log, controller, model)
    assert np.abs(again.error[0].numpy() - log.error).max() < 1e-12
    # A candidate effect with a trainable parameter: d(error)/d(parameter) exists and is
    # the finite-difference slope.
    candidate = ForceCrosstalk(x_to_z=0.0, y_to_z=0.01)
    (k,) = candidate.trainable("y_to_z")
    result = replay(log, controller, model, extra_effects=[candidate])
    loss = result.error[0, :, 2].pow(2).sum()
    loss.backward()
    step = 1e-4
    with torch.no_grad():
        k += step
        up = replay(log, controller, model, extra_effects=[candidate]).error[0, :, 2].pow(2).sum()
        k -= 2 * step
        down = replay(log, controller, model, extra_effects=[candidate]).error[0, :, 2].pow(2).sum()
    assert float(k.grad) == pytest.approx(float(up - down) / (2 * step), rel=1e-4)


def test_log_layout(twin, controller, short_move, tmp_path):
    result = simulate(short_move, controller, twin, seed=5)
    log = load_log(save_log(result.to_log(), tmp_path / "sim.npz"))
    assert log.sample_rate == FS and len(log) == len(short_move)
    assert np.allclose(log.f_ff[:, 2].mean(), NAPAS_MASSES[2] * 9.81, atol=1.0)
    assert np.array_equal(log.q, result.q_meas[0].numpy())
    assert log.meta["constant_velocity"] and "controller" in log.meta


# ----------------------------------------------------------------------------- (e)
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


def test_predictor_for_another_input_layout_is_refused(tmp_path):
    from napas_gpt.data.dataset import INPUT_NAMES
    from napas_gpt.export import PredictorSpec

    rng = np.random.default_rng(0)
    spec = PredictorSpec(
        kernel="rbf",
        input_mean=np.full(8, 0.01),
        input_scale=np.full(8, 0.02),
        output_mean=0.0,
        inducing=rng.standard_normal((5, 8)),
        weights=rng.standard_normal(5),
        outputscale=1.0,
        rbf_lengthscale=np.ones(8),
        domain_low=np.full(8, -1.0),
        domain_high=np.full(8, 1.0),
        clamp=10.0,
    )
    data = spec.to_dict()
    data["input_names"] = ["x", "y"] + list(INPUT_NAMES[2:])  # someone else's layout
    path = tmp_path / "foreign_spec.pt"
    torch.save(data, path)
    with pytest.raises(NapasError, match="foreign_spec.pt"):
        load_feedforward_predictor(path)
