"""napas_gpt.sim.plant: the rigid-body plant the loop simulates (its checks as one-line
errors, the enabled effects, their memory) and sim.problem's rigid-body wrenches."""

from __future__ import annotations

import pytest
import torch

from napas_gpt.constants import GRAVITY, NAPAS_MASSES
from napas_gpt.errors import NapasError
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.problem import gravity_wrench, rigid_body_feedforward
from napas_gpt.twin.effects import TiltTrend
from napas_gpt.twin.loop_effects import ActuatorDelay, EddyDamping, SensorPeriodicError


def test_enabled_effects_are_sorted_by_kind_and_their_memory_is_kept():
    delay = ActuatorDelay(delay=0.0012)
    plant = RigidBodyPlant(
        effects=[delay, EddyDamping(enabled=False), SensorPeriodicError()],
        position_noise=[5e-9] * 6,
    )
    assert plant.dynamic_effects == [delay] and [type(e) for e in plant.sensor_effects] == [
        SensorPeriodicError
    ]
    assert plant.history_samples(5e-4) >= 3  # 1.2 ms at 2 kHz reaches back 2.4 samples
    assert RigidBodyPlant().history_samples(5e-4) == 1
    assert plant.position_noise == (5e-9,) * 6


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"masses": (9.4,) * 5}, "masses"),
        ({"masses": (9.4, 9.4, -1.0, 1, 1, 1)}, "masses"),
        ({"gravity": float("nan")}, "gravity must be finite"),
        ({"effects": [TiltTrend()]}, "is a TiltTrend, not a DynamicEffect or SensorEffect"),
        ({"static_disturbance": 3.0}, "static_disturbance must be callable"),
    ],
)
def test_a_bad_plant_is_one_line(kwargs, match):
    with pytest.raises(NapasError, match="^RigidBodyPlant: .*" + match):
        RigidBodyPlant(**kwargs)


def test_the_weight_and_the_rigid_body_feedforward():
    plant = RigidBodyPlant.nominal()
    g = gravity_wrench(plant)
    assert g.tolist() == [0.0, 0.0, NAPAS_MASSES[2] * GRAVITY, 0.0, 0.0, 0.0]
    acc = torch.zeros(4, 6, dtype=torch.float64)
    acc[:, 0] = 2.0
    heavier = [1.02 * m for m in NAPAS_MASSES]  # a controller designed for 2 % more mass
    ff = rigid_body_feedforward(acc, heavier, plant, g)
    assert torch.allclose(ff[:, 0], torch.full((4,), 2.0 * heavier[0], dtype=torch.float64))
    assert torch.allclose(ff[:, 2], torch.full((4,), heavier[2] * GRAVITY, dtype=torch.float64))
