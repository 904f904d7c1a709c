r"""The simulated 6-DOF plant: rigid body, the twin's static disturbance, pluggable effects.

Rigid body
----------
After commutation and rigid-body decoupling every physical axis ``i`` (x, y, z, rx, ry,
rz; :data:`~napas_gpt.sim.control.AXIS_NAMES`) is a double integrator with mass or
inertia ``m_i``. The force is held over each sample (zero-order hold), which makes the
discretisation exact:

.. math::
    q_i[k+1] = q_i[k] + T_s v_i[k] + \frac{T_s^2}{2 m_i} F_i[k], \qquad
    v_i[k+1] = v_i[k] + \frac{T_s}{m_i} F_i[k].

The applied wrench (paper eq. 5 on z) is

.. math::
    F[k] = u_{cmd}[k] + \sum_j f_j(\text{state}) + e_z \big(F^{dist}(w_{true}[k]) - m g\big)
           + f_{exo}[k],

with ``u_cmd = u_fb + u_ff`` the commanded wrench (feedback plus feedforward), ``f_j`` the
dynamic effects below, ``F^dist`` the static z disturbance of the twin evaluated at the
*true* inputs ``w_true = [x, y, q_cm_true]`` (actual translator position, true air-mount
pose) and ``f_exo`` an optional exogenous force. The interferometers measure
``q_meas = q + n + sum_j g_j(state)`` with white noise ``n`` and the sensor effects
``g_j``.

Effects are :mod:`napas_gpt.effects` plug-ins (the twin's are in :mod:`napas_gpt.twin`);
:func:`napas_gpt.sim.twin_plant.plant_from_twin` makes the plant of a twin. This module
does not know the twin, so the gap's nominal model carries no twin code.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from torch import Tensor

from napas_gpt.constants import GRAVITY, NAPAS_MASSES
from napas_gpt.effects import DynamicEffect, Effect, SensorEffect
from napas_gpt.errors import NapasError, finite_number, positive_number, six_numbers

__all__ = ["DriftModel", "RigidBodyPlant", "StaticDisturbance"]

#: A static z disturbance model: ``w (..., 8) -> F (...)`` in N (torch, float64).
StaticDisturbance = Callable[[Tensor], Tensor]


class DriftModel(Protocol):
    """Motion of the true coil/metrology pose (e.g. :class:`napas_gpt.twin.plant.AirMountDrift`)."""

    def sample(
        self, t: np.ndarray, rng: np.random.Generator, offset: np.ndarray | None = None
    ) -> np.ndarray:
        """Pose trajectory (len(t) x 6) [m, rad] at times ``t`` [s]."""
        ...


@dataclass
class RigidBodyPlant:
    """What the closed-loop simulation needs to know about the stage (module docstring).

    Attributes:
        masses: (6,) masses / inertias of x, y, z, rx, ry, rz [kg, kg m^2].
        gravity: [m/s^2]; the plant feels ``-m_z g`` on z.
        static_disturbance: ``F^dist(w)`` [N] on z, or None (nominal rigid body).
        effects: dynamic and sensor effects (:class:`DynamicEffect`, :class:`SensorEffect`).
        position_noise: (6,) white interferometer noise std [m, rad] on the measured pose.
        pose_noise: (6,) white noise std of the coil/metrology pose estimate [m, rad].
        drift: air-mount motion model of the true coil/metrology pose, or None for a
            pose fixed at zero.
        ground_truth: JSON-able description written into logs (``twin_ground_truth``).
    """

    masses: tuple[float, ...] = NAPAS_MASSES
    gravity: float = GRAVITY
    static_disturbance: StaticDisturbance | None = None
    effects: list[Effect] = field(default_factory=list)
    position_noise: tuple[float, ...] = (0.0,) * 6
    pose_noise: tuple[float, ...] = (0.0,) * 6
    drift: DriftModel | None = None
    ground_truth: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = "RigidBodyPlant"
        self.masses = six_numbers(self.masses, "masses", where, positive_number)
        self.gravity = finite_number(self.gravity, "gravity", where)
        self.position_noise = six_numbers(self.position_noise, "position_noise", where)
        self.pose_noise = six_numbers(self.pose_noise, "pose_noise", where)
        self.effects = list(self.effects)
        for effect in self.effects:
            if not isinstance(effect, (DynamicEffect, SensorEffect)):
                raise NapasError(
                    f"{where}: effect {getattr(effect, 'name', effect)!r} is a "
                    f"{type(effect).__name__}, not a DynamicEffect or SensorEffect"
                )
        if self.static_disturbance is not None and not callable(self.static_disturbance):
            raise NapasError(f"{where}: static_disturbance must be callable w -> F or None")

    @property
    def dynamic_effects(self) -> list[DynamicEffect]:
        return [e for e in self.effects if isinstance(e, DynamicEffect) and e.enabled]

    @property
    def sensor_effects(self) -> list[SensorEffect]:
        return [e for e in self.effects if isinstance(e, SensorEffect) and e.enabled]

    def history_samples(self, ts: float) -> int:
        """Samples of memory the enabled effects need at sampling time ``ts`` (>= 1)."""
        effects = self.dynamic_effects + self.sensor_effects
        return max([1] + [int(e.history_samples(ts)) for e in effects])

    @classmethod
    def nominal(
        cls,
        masses: Sequence[float] = NAPAS_MASSES,
        gravity: float = GRAVITY,
        *,
        static_model: StaticDisturbance | None = None,
        effects: Sequence[Effect] = (),
    ) -> RigidBodyPlant:
        """The first-principles model: rigid body (+ a learned ``F^dist_hat`` + candidates).

        No noise, no air-mount motion model (a replay takes the pose from the log).
        """
        return cls(
            masses=tuple(masses),
            gravity=gravity,
            static_disturbance=static_model,
            effects=list(effects),
        )
