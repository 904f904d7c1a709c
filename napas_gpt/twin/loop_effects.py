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

import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import (
    DynamicEffect,
    LoopState,
    SensorEffect,
    above,
    axis_mask,
    flag,
    named_axes,
    named_axis,
    on_axis,
)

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
    defaults = {"damping": 40.0, "drag": 20.0, "characteristic_speed": 2.0, "in_plane_drag": True}
    checks = {"characteristic_speed": above(0.0, " m/s"), "in_plane_drag": flag}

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
    defaults = {"x_to_z": 0.02, "y_to_z": -0.015}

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
    defaults = {"delay": 1e-3, "axes": "all"}
    checks = {"delay": above(0.0, " s", inclusive=True), "axes": named_axes}

    def history_samples(self, ts: float) -> int:
        return int(math.floor(float(self.delay) / ts)) + 2

    def force(self, state: LoopState) -> Tensor:
        u = state.command
        n_samples = u.shape[1]
        # scale multiplies the returned difference, not tau (see forward).
        samples = self.delay / state.ts
        # The whole samples are an index, not differentiable; the fraction carries the
        # gradient of a trainable delay (detached here so torch does not warn on float()).
        whole = int(math.floor(float(torch.as_tensor(samples).detach())))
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
    defaults = {"error": 0.01, "axes": "z"}
    checks = {"error": above(-1.0, " (applied = (1 + error) cmd)"), "axes": named_axes}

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
    defaults = {
        "amplitude": 5e-9,
        "period": 316.4e-9,
        "phase": 0.0,
        "axis": "z",
        "source_axis": "y",
    }
    checks = {"period": above(0.0, " m"), "axis": named_axis, "source_axis": named_axis}

    def measurement_error(self, state: LoopState) -> Tensor:
        source = state.position[..., AXIS_NAMES.index(self.source_axis)]
        error = self.amplitude * torch.sin(2.0 * math.pi * source / self.period + self.phase)
        return on_axis(error, self.axis, state.position)
