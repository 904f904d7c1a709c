"""napas_gpt.twin.loop_effects in the closed loop: each effect changes the error in the
expected direction and size, and is off when disabled."""

from __future__ import annotations

import json

import numpy as np
import pytest

from napas_gpt.sim.loop import simulate
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin.loop_effects import (
    ActuatorDelay,
    EddyDamping,
    ForceCrosstalk,
    GainError,
    SensorPeriodicError,
)

FS = 2000.0
TS = 1.0 / FS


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
