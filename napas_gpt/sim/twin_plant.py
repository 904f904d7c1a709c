"""The twin as the simulator's "real" plant (the only sim module that knows the twin)."""

from __future__ import annotations

from collections.abc import Sequence

from napas_gpt.effects import DynamicEffect, Effect, SensorEffect
from napas_gpt.errors import NapasError, finite_number
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.twin.plant import Twin

__all__ = ["DEFAULT_ROTATION_NOISE", "plant_from_twin"]

#: Default rotational interferometer noise [rad]: the twin's 5 nm over a ~0.1 m lever arm.
DEFAULT_ROTATION_NOISE = 5e-8


def plant_from_twin(
    twin: Twin,
    *,
    effects: Sequence[Effect] = (),
    noise: bool = True,
    rotation_noise: float = DEFAULT_ROTATION_NOISE,
) -> RigidBodyPlant:
    """The twin as a plant: its masses, static effects, drift, sensors, loop effects.

    The twin's ``dynamic`` and ``sensor`` effects (:mod:`napas_gpt.twin.loop_effects`) plus
    ``effects`` are applied; ``noise=False`` switches the interferometer and pose
    estimate noise off (the air-mount motion stays).
    """
    if not isinstance(twin, Twin):
        raise NapasError(f"plant_from_twin: expected a Twin, got {type(twin).__name__}")
    loop_effects = [
        e for e in twin.effects.values() if isinstance(e, (DynamicEffect, SensorEffect))
    ]
    loop_effects += list(effects)
    static = (
        twin.static_disturbance
        if any(e.enabled and e.scale != 0.0 for e in twin.static_effects.values())
        else None
    )
    position = float(twin.sensors.position_noise)
    rotation = finite_number(rotation_noise, "rotation_noise", "plant_from_twin")
    return RigidBodyPlant(
        masses=(twin.mass,) * 3 + tuple(float(j) for j in twin.inertia),
        gravity=twin.gravity,
        static_disturbance=static,
        effects=loop_effects,
        position_noise=(position,) * 3 + (rotation,) * 3 if noise else (0.0,) * 6,
        pose_noise=tuple(twin.sensors.pose_noise) if noise else (0.0,) * 6,
        drift=twin.drift,
        ground_truth={
            "effects": twin.ground_truth(),
            "mass": twin.mass,
            "inertia": list(twin.inertia),
            "gravity": twin.gravity,
            "drift": {
                k: list(v) if isinstance(v, tuple) else v for k, v in vars(twin.drift).items()
            },
            "sensors": {
                "position_noise": position if noise else 0.0,
                "rotation_noise": rotation if noise else 0.0,
                "pose_noise": list(twin.sensors.pose_noise) if noise else [0.0] * 6,
            },
        },
    )
