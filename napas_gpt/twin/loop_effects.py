r"""The twin's loop effects: forces from the motion and commands, errors of the sensors.

They are :class:`~napas_gpt.effects.DynamicEffect` and
:class:`~napas_gpt.effects.SensorEffect` plug-ins (interface and causality rules in
:mod:`napas_gpt.effects`) that the closed-loop simulator evaluates on its loop signals; the
static effects are in :mod:`napas_gpt.twin.effects`. All live in ``conf/twin/napas.yaml``
under ``twin.effects`` (loop effects off by default) and are switched on like any other::

    python scripts/simulate.py twin.effects.force_crosstalk.enabled=true \
        twin.effects.actuator_delay.delay=5e-4

Several actuator effects add: each sees the commanded wrench, not the output of another
effect.

Defaults (each physically plausible for a planar motor of this size; their z-error change
on the validation trajectory is measured by
:func:`napas_gpt.sim.experiment.effect_z_error_change`, table in ``docs/benchmarks.md``):
``eddy_damping`` c_z = 40 N s/m, c_d = 20 N s/m, w = 2 m/s; ``force_crosstalk``
k_x = 0.02, k_y = -0.015 (1-2 % commutation error); ``actuator_delay`` 1 ms (two samples
at 2 kHz) on all axes; ``gain_error`` 1 % on z; ``sensor_periodic_error`` 5 nm at the
316.4 nm He-Ne half wavelength on z from y.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import (
    DynamicEffect,
    LoopState,
    SensorEffect,
    axis_mask,
    on_axis,
    parse_axes,
    parse_axis,
)
from napas_gpt.errors import NapasError, finite_number

__all__ = [
    "ActuatorDelay",
    "EddyDamping",
    "ForceCrosstalk",
    "GainError",
    "SensorPeriodicError",
]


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
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.damping = finite_number(damping, "damping", where)
        self.drag = finite_number(drag, "drag", where)
        self.characteristic_speed = finite_number(
            characteristic_speed, "characteristic_speed", where
        )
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
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        self.x_to_z = finite_number(x_to_z, "x_to_z", f"effect {self.name}")
        self.y_to_z = finite_number(y_to_z, "y_to_z", f"effect {self.name}")

    def force(self, state: LoopState) -> Tensor:
        u = state.command
        fz = self.x_to_z * u[..., 0] + self.y_to_z * u[..., 1]
        return on_axis(fz, "z", u)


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
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.delay = finite_number(delay, "delay", where)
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
        return (applied - u) * axis_mask(self.axes, self.where)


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
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.error = finite_number(error, "error", where)
        if self.error <= -1.0:
            raise NapasError(
                f"{where}: error must be > -1 (applied = (1 + error) cmd), got {error}"
            )
        self.axes = [AXIS_NAMES[i] for i in parse_axes(axes, where)]

    def force(self, state: LoopState) -> Tensor:
        return self.error * state.command * axis_mask(self.axes, self.where)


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
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.amplitude = finite_number(amplitude, "amplitude", where)
        self.period = finite_number(period, "period", where)
        if self.period <= 0.0:
            raise NapasError(f"{where}: period must be > 0 m, got {period}")
        self.phase = finite_number(phase, "phase", where)
        self.axis = AXIS_NAMES[parse_axis(axis, where)]
        self.source_axis = AXIS_NAMES[parse_axis(source_axis, where)]

    def measurement_error(self, state: LoopState) -> Tensor:
        source = state.position[..., AXIS_NAMES.index(self.source_axis)]
        error = self.amplitude * torch.sin(2.0 * math.pi * source / self.period + self.phase)
        return on_axis(error, self.axis, state.position)
