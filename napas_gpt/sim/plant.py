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

Effects plug-in interface
-------------------------
A :class:`DynamicEffect` (``kind = "dynamic"``) returns an additive wrench
``force(state) -> (B, T, 6)`` [N, N m] from a :class:`LoopState` (true positions,
velocities, accelerations, the commanded wrench and time, all ``(B, T, 6)``). A
:class:`SensorEffect` (``kind = "sensor"``) returns the measurement error
``measurement_error(state) -> (B, T, 6)`` [m, rad] added to the true pose. Both must be
*causal*: sample ``k`` of the output may depend on samples ``<= k`` only, and the signal
before the first sample is taken as constant (the stage rested there); ``history_samples``
says how many samples (including the current one) an effect needs to see. Both are torch
functions, so their parameters can be fitted by gradient descent
(:meth:`DynamicEffect.trainable`). Every effect has ``enabled`` and ``scale`` (1 = the documented default
magnitude) like the twin's static effects (:mod:`napas_gpt.twin.effects`).

How to switch them on
---------------------
They are ordinary twin effects and live in ``twin.effects``: ``conf/sim/default.yaml``
(a ``_global_`` package) lists all five below under ``twin.effects`` with
``enabled: false``, so with ``conf/simulate.yaml``::

    python scripts/simulate.py twin.effects.force_crosstalk.enabled=true \
        twin.effects.actuator_delay.delay=5e-4

and a config without that file adds one with
``+twin.effects.eddy_damping._target_=napas_gpt.sim.plant.EddyDamping``.
:meth:`RigidBodyPlant.from_twin` picks every ``dynamic`` and ``sensor`` effect out of
the twin (the static ones make ``F^dist``). Several actuator effects add: each sees the
commanded wrench, not the output of another effect.

Default magnitudes (z-error change on the default validation trajectory)
-----------------------------------------------------------------------
Each default switched on alone in the twin, on the paper trajectory of
``conf/trajectory/paper.yaml`` (2 mm/s, 9.5 Hz loop, no GP feedforward, seed 0): the
l2/sqrt(N) and l_inf of the *change* of the measured z error, against the part of the z
error that the 5 nm interferometer noise makes (l2 5.1 nm, l_inf 25 nm). Computed with
:func:`napas_gpt.sim.experiment.effect_z_error_change`;
``tests/sim/test_loop.py`` checks the directions on a faster move.

=========================  ==============================================  ======  =======
effect                     default                                         l2      l_inf
=========================  ==============================================  ======  =======
``eddy_damping``           c_z = 40 N s/m, c_d = 20 N s/m, w = 2 m/s       10 nm   182 nm
``force_crosstalk``        k_x = 0.02, k_y = -0.015 (1-2 % commutation)    15 nm   263 nm
``actuator_delay``         tau = 1 ms (two samples at 2 kHz), all axes     6.8 nm  103 nm
``gain_error``             eps = 1 % on z                                  76 nm   223 nm
``sensor_periodic_error``  a = 5 nm, lambda_s = 316.4 nm (He-Ne / 2), y    3.5 nm  8.9 nm
=========================  ==============================================  ======  =======

At 2 mm/s the eddy lift is negligible; its z change comes from the in-plane drag, which
moves x, y by ~um and so shifts ``F_dist``. Faster scans scale the motion effects up.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from napas_gpt.errors import NapasError
from napas_gpt.sim.control import AXIS_NAMES, NAPAS_MASSES
from napas_gpt.twin.effects import Effect
from napas_gpt.twin.plant import AirMountDrift, Twin

__all__ = [
    "ActuatorDelay",
    "DynamicEffect",
    "EddyDamping",
    "ForceCrosstalk",
    "GainError",
    "LoopState",
    "RigidBodyPlant",
    "SensorEffect",
    "SensorPeriodicError",
    "StaticDisturbance",
    "parse_axes",
]

DTYPE = torch.float64

#: A static z disturbance model: ``w (..., 8) -> F (...)`` in N (torch, float64).
StaticDisturbance = Callable[[Tensor], Tensor]

#: Default rotational interferometer noise [rad]: the twin's 5 nm over a ~0.1 m lever arm.
DEFAULT_ROTATION_NOISE = 5e-8


def parse_axes(axes: str | Iterable[str] | Iterable[int], where: str) -> tuple[int, ...]:
    """Axis indices from ``"all"``, one name (``"z"``), names or indices (0..5)."""
    if isinstance(axes, str):
        if axes == "all":
            return tuple(range(len(AXIS_NAMES)))
        items: list[Any] = [axes]
    else:
        try:
            items = list(axes)
        except TypeError:
            raise NapasError(
                f"{where}: axes must be 'all', a name or a list, got {axes!r}"
            ) from None
    out = []
    for item in items:
        if isinstance(item, str):
            if item not in AXIS_NAMES:
                raise NapasError(f"{where}: unknown axis {item!r}, expected one of {AXIS_NAMES}")
            out.append(AXIS_NAMES.index(item))
        elif isinstance(item, (int, np.integer)) and 0 <= int(item) < len(AXIS_NAMES):
            out.append(int(item))
        else:
            raise NapasError(f"{where}: bad axis {item!r}, expected a name of {AXIS_NAMES}")
    if not out:
        raise NapasError(f"{where}: no axes selected")
    return tuple(sorted(set(out)))


def _axis_name(axis: str | int, where: str) -> int:
    """Index of exactly one axis."""
    if axis == "all":
        raise NapasError(f"{where}: expected one axis of {AXIS_NAMES}, got 'all'")
    return parse_axes([axis], where)[0]


def _finite(value: Any, name: str, where: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise NapasError(f"{where}: {name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise NapasError(f"{where}: {name} must be finite, got {value!r}")
    return number


@dataclass(frozen=True)
class LoopState:
    """Closed-loop signals an effect sees (torch float64, axis order x, y, z, rx, ry, rz).

    Attributes:
        t: (T,) sample times [s].
        position: (B, T, 6) true translator pose q [m, rad].
        velocity: (B, T, 6) true velocity [m/s, rad/s].
        acceleration: (B, T, 6) mean acceleration over the previous sample interval,
            ``(v[k] - v[k-1]) / Ts`` (0 at the first sample: the stage rested before);
            the backward difference keeps an effect free of algebraic loops.
        command: (B, T, 6) commanded wrench ``u_fb + u_ff`` [N, N m].
        ts: sampling time [s].
    """

    t: Tensor
    position: Tensor
    velocity: Tensor
    acceleration: Tensor
    command: Tensor
    ts: float

    @property
    def batch(self) -> int:
        return int(self.position.shape[0])


class _LoopEffect(Effect):
    """Common parts of dynamic and sensor effects: causality window, trainable parameters."""

    def history_samples(self, ts: float) -> int:
        """Samples (including the current one) the effect needs to see at sampling time ``ts``."""
        return 1

    def trainable(self, *names: str) -> list[torch.nn.Parameter]:
        """Turn the named float parameters into ``nn.Parameter`` s (float64) and return them.

        Use it to fit an effect to a log with :func:`napas_gpt.sim.loop.replay`; the
        twin's effects keep plain floats (so ``twin.ground_truth()`` records them).
        """
        params = []
        for name in names:
            value = getattr(self, name, None)
            if isinstance(value, torch.nn.Parameter):
                params.append(value)
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise NapasError(f"effect {self.name}: {name!r} is not a float parameter")
            param = torch.nn.Parameter(torch.tensor(float(value), dtype=DTYPE))
            delattr(self, name)
            self.register_parameter(name, param)
            params.append(param)
        return params

    def _zeros(self, state: LoopState) -> Tensor:
        return torch.zeros_like(state.position)


class DynamicEffect(_LoopEffect):
    """An additive wrench from the motion / commands. Subclasses implement :meth:`force`."""

    kind = "dynamic"

    def force(self, state: LoopState) -> Tensor:  # pragma: no cover - abstract
        """Additive wrench (B, T, 6) [N, N m]; causal in time (module docstring)."""
        raise NotImplementedError

    def forward(self, state: LoopState) -> Tensor:
        if not self.enabled or self.scale == 0.0:
            return self._zeros(state)
        return self.scale * self.force(state)


class SensorEffect(_LoopEffect):
    """A measurement error from the true state. Subclasses implement :meth:`measurement_error`."""

    kind = "sensor"

    def measurement_error(self, state: LoopState) -> Tensor:  # pragma: no cover - abstract
        """Error added to the measured pose (B, T, 6) [m, rad]; causal in time."""
        raise NotImplementedError

    def forward(self, state: LoopState) -> Tensor:
        if not self.enabled or self.scale == 0.0:
            return self._zeros(state)
        return self.scale * self.measurement_error(state)


class EddyDamping(DynamicEffect):
    r"""Eddy currents induced in the coil array's conductive parts by the moving magnets.

    Thin-conducting-sheet model (a magnet array moving at in-plane speed ``s = |v_xy|``
    over a sheet with characteristic speed ``w = 2 / (mu0 sigma d)``): for ``s << w`` the
    drag grows linearly, ``c_d s``, and the repulsive (lift) force quadratically,
    ``c_d s^2 / w``; a vertical velocity is damped like the drag:

    .. math::
        F_z = -c_z v_z + \frac{c_d}{w} (v_x^2 + v_y^2), \qquad
        F_{x,y} = -c_d v_{x,y} \ \ (\text{if in\_plane\_drag}).

    Args:
        damping: ``c_z`` [N s/m], z damping.
        drag: ``c_d`` [N s/m], in-plane drag coefficient.
        characteristic_speed: ``w`` [m/s] (> 0).
        in_plane_drag: also apply the in-plane drag on x and y.

    The default ``w = 2 m/s`` is at the strong end (the sheet formula for 1 mm aluminium
    gives ~45 m/s): it makes the lift visible above the noise at mm/s scan speeds. The
    in-plane drag disturbs x and y, which the static disturbance turns into z error.
    """

    name = "eddy_damping"

    def __init__(
        self,
        *,
        damping: float = 40.0,
        drag: float = 20.0,
        characteristic_speed: float = 2.0,
        in_plane_drag: bool = True,
        enabled: bool = True,
        scale: float = 1.0,
    ) -> None:
        super().__init__(enabled=enabled, scale=scale)
        where = f"effect {self.name}"
        self.damping = _finite(damping, "damping", where)
        self.drag = _finite(drag, "drag", where)
        self.characteristic_speed = _finite(characteristic_speed, "characteristic_speed", where)
        if self.characteristic_speed <= 0.0:
            raise NapasError(
                f"{where}: characteristic_speed must be > 0 m/s, got {characteristic_speed}"
            )
        self.in_plane_drag = bool(in_plane_drag)

    def force(self, state: LoopState) -> Tensor:
        v = state.velocity
        speed_sq = v[..., 0] ** 2 + v[..., 1] ** 2
        fz = -self.damping * v[..., 2] + self.drag / self.characteristic_speed * speed_sq
        zero = torch.zeros_like(fz)
        if self.in_plane_drag:
            fx, fy = -self.drag * v[..., 0], -self.drag * v[..., 1]
        else:
            fx = fy = zero
        return torch.stack([fx, fy, fz, zero, zero, zero], dim=-1)


class ForceCrosstalk(DynamicEffect):
    r"""Commutation error: in-plane force commands leak into the z force.

    .. math:: F_z = k_x F_{x,cmd} + k_y F_{y,cmd}

    (a decoupling matrix computed for a slightly wrong magnet/coil geometry). Defaults
    ``k_x = 0.02``, ``k_y = -0.015``: a 1-2 % commutation error.
    """

    name = "force_crosstalk"

    def __init__(
        self,
        *,
        x_to_z: float = 0.02,
        y_to_z: float = -0.015,
        enabled: bool = True,
        scale: float = 1.0,
    ) -> None:
        super().__init__(enabled=enabled, scale=scale)
        self.x_to_z = _finite(x_to_z, "x_to_z", f"effect {self.name}")
        self.y_to_z = _finite(y_to_z, "y_to_z", f"effect {self.name}")

    def force(self, state: LoopState) -> Tensor:
        u = state.command
        fz = self.x_to_z * u[..., 0] + self.y_to_z * u[..., 1]
        out = torch.zeros_like(u)
        return out.index_copy(-1, torch.tensor([2]), fz.unsqueeze(-1))


class ActuatorDelay(DynamicEffect):
    r"""The amplifiers apply the commanded wrench ``tau`` seconds late.

    With ``tau = (n + f) T_s`` (integer ``n``, ``0 <= f < 1``) the applied wrench per
    sample is the linear interpolation of the held command,

    .. math:: u_{appl}[k] = (1 - f)\, u_{cmd}[k - n] + f\, u_{cmd}[k - n - 1],

    which is exact for whole-sample delays and, for fractional ones, applies the same
    impulse (velocity increment) per sample as the exactly delayed ZOH command. The
    effect returns ``u_appl - u_cmd`` on the selected axes. Default 1 ms on all axes (two
    samples at 2 kHz: one sample of computation plus amplifier and ZOH latency; it costs
    the 9.5 Hz loop ~3.4 deg of phase margin).
    """

    name = "actuator_delay"

    def __init__(
        self,
        *,
        delay: float = 1e-3,
        axes: str | list[str] = "all",
        enabled: bool = True,
        scale: float = 1.0,
    ) -> None:
        super().__init__(enabled=enabled, scale=scale)
        where = f"effect {self.name}"
        self.delay = _finite(delay, "delay", where)
        if self.delay < 0.0:
            raise NapasError(f"{where}: delay must be >= 0 s, got {delay}")
        self.axes = [AXIS_NAMES[i] for i in parse_axes(axes, where)]

    def history_samples(self, ts: float) -> int:
        return int(math.floor(float(self.delay) / ts)) + 2

    def force(self, state: LoopState) -> Tensor:
        u = state.command
        n_samples = u.shape[1]
        # scale multiplies the returned difference, not tau (see forward).
        samples = self.delay / state.ts
        whole = int(math.floor(float(samples)))
        fraction = samples - whole
        k = torch.arange(n_samples)
        # Before the first sample the command is taken as constant (stage at rest).
        late = u[:, torch.clamp(k - whole, min=0)]
        later = u[:, torch.clamp(k - whole - 1, min=0)]
        applied = (1.0 - fraction) * late + fraction * later
        mask = torch.zeros(len(AXIS_NAMES), dtype=DTYPE)
        mask[list(parse_axes(self.axes, self.name))] = 1.0
        return (applied - u) * mask


class GainError(DynamicEffect):
    r"""Actuator constant error: the applied wrench is ``(1 + eps)`` times the command.

    Returns ``eps * u_cmd`` on the selected axes (default z, ``eps = 1 %``: a typical
    motor-constant / commutation calibration error). On z the command carries ``m g``,
    so the effect also shifts the force the integrator has to hold.
    """

    name = "gain_error"

    def __init__(
        self,
        *,
        error: float = 0.01,
        axes: str | list[str] = "z",
        enabled: bool = True,
        scale: float = 1.0,
    ) -> None:
        super().__init__(enabled=enabled, scale=scale)
        where = f"effect {self.name}"
        self.error = _finite(error, "error", where)
        if self.error <= -1.0:
            raise NapasError(
                f"{where}: error must be > -1 (applied = (1 + error) cmd), got {error}"
            )
        self.axes = [AXIS_NAMES[i] for i in parse_axes(axes, where)]

    def force(self, state: LoopState) -> Tensor:
        mask = torch.zeros(len(AXIS_NAMES), dtype=DTYPE)
        mask[list(parse_axes(self.axes, self.name))] = 1.0
        return self.error * state.command * mask


class SensorPeriodicError(SensorEffect):
    r"""Interferometer periodic nonlinearity (polarisation mixing / ghost reflections).

    .. math:: q_{meas,j} = q_j + a \sin(2 \pi\, q_{src} / \lambda_s + \phi)

    on the measured axis ``j`` (default z), periodic in the true position of the source
    axis (default y: the z beam is folded over a 45 degree mirror, so its optical path
    changes with the in-plane motion). Defaults ``a = 5 nm`` and ``lambda_s = 316.4 nm``
    (half the He-Ne wavelength, a single-pass interferometer's period). At mm/s the error
    runs far above the 1 kHz Nyquist frequency: sampled, it looks like extra noise on the
    measured error, which the loop partly feeds through to the true position.
    """

    name = "sensor_periodic_error"

    def __init__(
        self,
        *,
        amplitude: float = 5e-9,
        period: float = 316.4e-9,
        phase: float = 0.0,
        axis: str = "z",
        source_axis: str = "y",
        enabled: bool = True,
        scale: float = 1.0,
    ) -> None:
        super().__init__(enabled=enabled, scale=scale)
        where = f"effect {self.name}"
        self.amplitude = _finite(amplitude, "amplitude", where)
        self.period = _finite(period, "period", where)
        if self.period <= 0.0:
            raise NapasError(f"{where}: period must be > 0 m, got {period}")
        self.phase = _finite(phase, "phase", where)
        self.axis = AXIS_NAMES[_axis_name(axis, where)]
        self.source_axis = AXIS_NAMES[_axis_name(source_axis, where)]

    def measurement_error(self, state: LoopState) -> Tensor:
        source = state.position[..., AXIS_NAMES.index(self.source_axis)]
        error = self.amplitude * torch.sin(2.0 * math.pi * source / self.period + self.phase)
        out = torch.zeros_like(state.position)
        index = torch.tensor([AXIS_NAMES.index(self.axis)])
        return out.index_copy(-1, index, error.unsqueeze(-1))


def _as_six(values: Any, name: str, where: str, *, positive: bool = False) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except TypeError:
        raise NapasError(f"{where}: {name} must be a list of 6 numbers, got {values!r}") from None
    if len(out) != len(AXIS_NAMES) or not all(math.isfinite(v) for v in out):
        raise NapasError(f"{where}: {name} must be 6 finite numbers, got {values!r}")
    if positive and not all(v > 0 for v in out):
        raise NapasError(f"{where}: {name} must be > 0, got {values!r}")
    if not positive and not all(v >= 0 for v in out):
        raise NapasError(f"{where}: {name} must be >= 0, got {values!r}")
    return out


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
    gravity: float = 9.81
    static_disturbance: StaticDisturbance | None = None
    effects: list[Effect] = field(default_factory=list)
    position_noise: tuple[float, ...] = (0.0,) * 6
    pose_noise: tuple[float, ...] = (0.0,) * 6
    drift: AirMountDrift | None = None
    ground_truth: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = "RigidBodyPlant"
        self.masses = _as_six(self.masses, "masses", where, positive=True)
        self.gravity = _finite(self.gravity, "gravity", where)
        self.position_noise = _as_six(self.position_noise, "position_noise", where)
        self.pose_noise = _as_six(self.pose_noise, "pose_noise", where)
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
    def from_twin(
        cls,
        twin: Twin,
        *,
        effects: Sequence[Effect] = (),
        noise: bool = True,
        rotation_noise: float = DEFAULT_ROTATION_NOISE,
    ) -> RigidBodyPlant:
        """The twin as a plant: its masses, static effects, drift, sensors, loop effects.

        The twin's ``dynamic`` and ``sensor`` effects (see the module docstring) plus
        ``effects`` are applied; ``noise=False`` switches the interferometer and pose
        estimate noise off (the air-mount motion stays).
        """
        if not isinstance(twin, Twin):
            raise NapasError(
                f"RigidBodyPlant.from_twin: expected a Twin, got {type(twin).__name__}"
            )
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
        rotation = _finite(rotation_noise, "rotation_noise", "RigidBodyPlant.from_twin")
        return cls(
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

    @classmethod
    def nominal(
        cls,
        masses: Sequence[float] = NAPAS_MASSES,
        gravity: float = 9.81,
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
