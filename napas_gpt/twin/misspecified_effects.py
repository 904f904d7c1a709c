r"""Loop effects whose *form* lies outside the gap diagnosis' candidate library.

The gap diagnosis (:mod:`napas_gpt.gap`) explains a sim-to-real gap with a library of
candidates: linear eddy damping ``c v`` (and the thin-sheet lift ``c v^2 / w`` on z),
crosstalk ``k F_cmd`` into z, a pure delay, a gain error, an interferometer periodic error
at 316.4 nm (2 harmonics). These plug-ins give a "real" machine effects of *another* form,
for a misspecified benchmark, each physically motivated and of a realistic (or, where
said, detectability-driven) size; they plug in like :mod:`napas_gpt.twin.loop_effects`
(interface and causality rules in :mod:`napas_gpt.effects`). One concept, the benchmark's
family of misspecified effects, kept in one file although it passes 600 lines::

    plant = plant_from_twin(twin, effects=[AmplifierLag(), FlexibleMode()])
    result = simulate(traj, design_controller(), plant, seed=0)

They are not in the twin's config registry (:data:`napas_gpt.twin.config.TWIN_EFFECTS`):
no default, config or log changes. All are torch float64 over the batch and the whole
trajectory; the filters (:class:`AmplifierLag`, :class:`FlexibleMode`) are exact
discretisations applied as convolutions with their analytic impulse responses (their
parameters stay differentiable), the input before the first sample taken as constant (the
stage rested) through the filter's exact DC gain.

A mass error needs no plug-in: a twin whose ``mass`` differs from the controller's design
masses is the plant (``tests/twin/test_misspecified_effects.py::test_mass_error_recipe``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.signal
import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import (
    DTYPE,
    DynamicEffect,
    LoopState,
    SensorEffect,
    axis_mask,
    flag,
    named_axes,
    named_axis,
    on_axis,
)
from napas_gpt.errors import NapasError, finite_number, nonnegative_number, positive_number
from napas_gpt.twin.loop_effects import SensorPeriodicError

__all__ = [
    "AmplifierLag",
    "ColouredSensorNoise",
    "CrossAxisCrosstalk",
    "EncoderPeriodicError",
    "FlexibleMode",
    "PositionDependentForce",
    "QuadraticDrag",
    "SlowForceDrift",
]

_X, _Y, _Z = (AXIS_NAMES.index(a) for a in ("x", "y", "z"))
#: Relative size of the impulse-response tail a filter kernel may drop.
_TAIL = 1e-16


def _float(x: Any) -> float:
    """A float or a (trainable) parameter's value as a float (no graph)."""
    return float(x.detach()) if isinstance(x, Tensor) else float(x)


def _value(x: Any) -> Tensor:
    """A float or a (trainable) parameter as a float64 tensor (the graph kept)."""
    return x if isinstance(x, Tensor) else torch.tensor(float(x), dtype=DTYPE)


def _causal_filter(u: Tensor, h: Tensor, dc: Tensor) -> Tensor:
    r"""``y[k] = sum_n h[n] u[k - n]`` along dim 1 with ``u[j < 0] = u[0]`` (rested before).

    ``h`` (N,) is the impulse response (only its first T samples matter), ``dc`` the
    filter's exact DC gain ``sum_n h[n]`` (the infinite sum): ``y = h * (u - u_0) + dc u_0``,
    exact however ``h`` was truncated beyond T. Short kernels are shift-added, long ones
    convolved by FFT (float64, ~1e-15 relative).
    """
    n_samples = u.shape[1]
    h = h[:n_samples]
    u0 = u[:, :1]
    du = u - u0
    if h.shape[0] <= 64:
        y = h[0] * du
        for n in range(1, h.shape[0]):
            y = y + h[n] * torch.nn.functional.pad(du[:, :-n], (0, 0, n, 0))
    else:
        length = 1 << (n_samples + h.shape[0] - 2).bit_length()
        spectrum = torch.fft.rfft(du, n=length, dim=1) * torch.fft.rfft(h, n=length)[:, None]
        y = torch.fft.irfft(spectrum, n=length, dim=1)[:, :n_samples]
    return y + dc * u0


def _point(value: Any, name: str, where: str) -> tuple[float, float]:
    """A parameter check: a finite ``(x, y)`` [m]."""
    try:
        x, y = (finite_number(c, name, where) for c in value)
    except (TypeError, ValueError):
        raise NapasError(f"{where}: {name} must be (x, y) [m], got {value!r}") from None
    return x, y


def _damping_ratio(value: Any, name: str, where: str) -> float:
    """A parameter check: a damping ratio in (0, 1)."""
    zeta = finite_number(value, name, where)
    if not 0.0 < zeta < 1.0:
        raise NapasError(f"{where}: {name} must be in (0, 1), got {value}")
    return zeta


def _frequencies(value: Any, name: str, where: str) -> list[float]:
    """A parameter check: a non-empty list of positive frequencies [Hz]."""
    try:
        frequencies = [positive_number(f, name, where) for f in value]
    except TypeError:
        raise NapasError(
            f"{where}: {name} must be a list of frequencies [Hz], got {value!r}"
        ) from None
    if not frequencies:
        raise NapasError(f"{where}: {name} must not be empty")
    return frequencies


def _seed(value: Any, name: str, where: str) -> int:
    """A parameter check: an integer >= 0 (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise NapasError(f"{where}: {name} must be an integer >= 0, got {value!r}")
    return int(value)


class QuadraticDrag(DynamicEffect):
    r"""A drag growing with the squared speed (the library's eddy drag is linear in v).

    .. math::
        F_{x,y} = -c_2\, |v_{xy}|\, v_{x,y}, \qquad F_z = -c_{2z} |v_z| v_z,
        \qquad |v_{xy}| = \sqrt{v_x^2 + v_y^2}

    Args:
        coefficient: ``c_2`` [N s^2/m^2] (>= 0), in-plane.
        z_coefficient: ``c_{2z}`` [N s^2/m^2] (>= 0), on z (tracking-error motion only).

    Default ``c_2 = 400 N s^2/m^2``: 1 N at 50 mm/s, the library's eddy default
    (20 N s/m x 0.05 m/s) at the validation speed, i.e. *detectability-driven*: the
    physical quadratic drags of this stage are far smaller (air shear in the 1 mm gap is
    laminar, ~0.1 mN; a rolling cable loop's momentum flux ``lambda v^2 / 4`` with
    lambda ~ 1 kg/m is ~1 mN), so read it as a speed-dependent drag law of unknown origin
    of the eddy default's size. ``|v| v`` keeps a zero gradient at v = 0.
    """

    name = "quadratic_drag"
    defaults = {"coefficient": 400.0, "z_coefficient": 0.0}
    checks = {"coefficient": nonnegative_number, "z_coefficient": nonnegative_number}

    def force(self, state: LoopState) -> Tensor:
        v = state.velocity
        speed_sq = v[..., _X] ** 2 + v[..., _Y] ** 2
        moving = speed_sq > 0
        # sqrt has an infinite slope at 0: keep it out of the graph there.
        speed = torch.where(moving, torch.sqrt(torch.where(moving, speed_sq, 1.0)), 0.0)
        fx = -self.coefficient * speed * v[..., _X]
        fy = -self.coefficient * speed * v[..., _Y]
        fz = -self.z_coefficient * v[..., _Z].abs() * v[..., _Z]
        zero = torch.zeros_like(fx)
        return torch.stack([fx, fy, fz, zero, zero, zero], dim=-1)


class AmplifierLag(DynamicEffect):
    r"""First-order current-amplifier lag: the coils get a low-passed command.

    The amplifiers turn the held (ZOH) command into currents with a first-order lag,
    ``tau dF/dt = u_cmd - F``. Per sample, exactly (ZOH input, ``a = e^{-T_s / tau}``),
    the state at the sample instants and the *mean* force over the sample are

    .. math::
        F[k+1] = a F[k] + (1 - a) u[k], \qquad
        \bar F[k] = u[k] + \beta (F[k] - u[k]), \quad \beta = \frac{\tau}{T_s} (1 - a),

    i.e. ``bar F = [(1 - beta) + (beta - a) z^-1] / (1 - a z^-1) u``. The rigid body gets
    ``bar F`` held over the sample: the exact impulse (velocity increment) of the lagged
    force, as :class:`~napas_gpt.twin.loop_effects.ActuatorDelay` does for a fractional
    delay. The effect returns ``bar F - u_cmd`` on ``axes``.

    Args:
        time_constant: ``tau`` [s] (>= 0; 0 is no lag).
        axes: the lagging axes (default all: every wrench component is a combination of
            the same coil currents, so identical amplifiers lag the whole wrench alike).

    Default ``tau = 0.4 ms``: a 400 Hz current-loop bandwidth, the slow end for the
    high-inductance coils of a planar motor. Within the 9.5 Hz loop it acts like a delay
    of ~tau (``1 - j w tau``); the form differs above ~100 Hz.
    """

    name = "amplifier_lag"
    defaults = {"time_constant": 4e-4, "axes": "all"}
    checks = {"time_constant": nonnegative_number, "axes": named_axes}

    def _pole(self, ts: float) -> float:
        tau = _float(self.time_constant)
        return math.exp(-ts / tau) if tau > 0 else 0.0

    def history_samples(self, ts: float) -> int:
        a = self._pole(ts)
        return 1 if a == 0.0 else 2 + math.ceil(math.log(_TAIL) / math.log(a))

    def kernel(self, ts: float, n_samples: int) -> Tensor:
        """Impulse response ``h`` (n,) of ``u -> bar F``: ``1 - beta``, ``beta (1 - a) a^(n-1)``."""
        tau = _value(self.time_constant)
        n = min(self.history_samples(ts), max(int(n_samples), 1))
        if _float(tau) == 0.0:
            return torch.ones(1, dtype=DTYPE) + 0.0 * tau
        a = torch.exp(-ts / tau)
        beta = tau / ts * (1.0 - a)
        powers = a ** torch.arange(max(n - 1, 0), dtype=DTYPE)
        return torch.cat([(1.0 - beta).reshape(1), beta * (1.0 - a) * powers])

    def force(self, state: LoopState) -> Tensor:
        u = state.command
        h = self.kernel(state.ts, u.shape[1])
        applied = _causal_filter(u, h, torch.ones((), dtype=DTYPE))
        return (applied - u) * axis_mask(self.axes, self.where)


class CrossAxisCrosstalk(DynamicEffect):
    r"""Position-dependent commutation crosstalk: in-plane force leaks into z with the
    magnet phase.

    .. math::
        F_z = k \left[F_{x,cmd} \cos\!\Big(\frac{2\pi x}{p} + \phi_x\Big)
              + F_{y,cmd} \cos\!\Big(\frac{2\pi y}{p} + \phi_y\Big)\right]

    The commutation computes the coil currents from the measured magnet phase; a
    field-harmonic / geometry error of the magnet array makes the in-plane current set
    also produce a z force whose sign and size follow the electrical angle, so the leak
    oscillates with the position over one magnet pitch (the library's
    :class:`~napas_gpt.twin.loop_effects.ForceCrosstalk` is a constant ``k F_cmd``, the
    static magnet ripple a z force of position alone).

    Args:
        gain: ``k`` (dimensionless), default 0.01 (a 1 % commutation error).
        pitch: ``p`` [m] (> 0), default 0.027 (the twin's magnet pitch).
        phase_x, phase_y: ``phi_x, phi_y`` [rad].
    """

    name = "cross_axis_crosstalk"
    defaults = {"gain": 0.01, "pitch": 0.027, "phase_x": 0.0, "phase_y": 0.0}
    checks = {"pitch": positive_number}

    def force(self, state: LoopState) -> Tensor:
        u, q = state.command, state.position
        k = 2.0 * math.pi / self.pitch
        fz = self.gain * (
            u[..., _X] * torch.cos(k * q[..., _X] + self.phase_x)
            + u[..., _Y] * torch.cos(k * q[..., _Y] + self.phase_y)
        )
        return on_axis(fz, "z", u)


class EncoderPeriodicError(SensorPeriodicError):
    r"""Interpolation error of a grating encoder: a periodic error off the He-Ne period.

    .. math:: q_{meas,j} = q_j + a_1 \sin(2\pi q_{src} / \lambda_s + \phi)
              + a_2 \sin(4\pi q_{src} / \lambda_s + \phi_2)

    (the base class' term plus its second harmonic). Quadrature-signal offsets give the
    first harmonic, amplitude / phase mismatch of the two channels the second. Defaults:
    ``lambda_s = 2 um`` (the signal period of a 4 um-pitch planar grating read with a
    double pass), ``a_1 = 5 nm``, ``a_2 = 2 nm`` (0.25 % / 0.1 % of the signal period,
    well inside the usual +-1 % interpolation-error spec; a_1 is the library default's
    5 nm), on z from y like the base class. 2 um is no
    harmonic of the library's 316.4 nm (or of lambda/4 = 158.2 nm, which *is* the
    library's second harmonic) and far below its 0.5-5 mm search range. Like the base
    class it runs far above Nyquist at mm/s (25 kHz at 50 mm/s): sampled, it looks like
    extra noise on the measured axis.

    Args: those of :class:`~napas_gpt.twin.loop_effects.SensorPeriodicError` plus
    ``second_harmonic`` ``a_2`` [m] and ``second_phase`` ``phi_2`` [rad].
    """

    name = "encoder_periodic_error"
    defaults = {
        **SensorPeriodicError.defaults,
        "period": 2e-6,
        "second_harmonic": 2e-9,
        "second_phase": 0.0,
    }

    def measurement_error(self, state: LoopState) -> Tensor:
        out = super().measurement_error(state)
        source = state.position[..., AXIS_NAMES.index(self.source_axis)]
        # Reduce modulo the period before the trig functions: q / lambda is ~1e4 here.
        phase = 4.0 * math.pi * torch.remainder(source, self.period) / self.period
        second = self.second_harmonic * torch.sin(phase + self.second_phase)
        index = torch.tensor([AXIS_NAMES.index(self.axis)])
        return out.index_add(-1, index, second.unsqueeze(-1))


class SlowForceDrift(DynamicEffect):
    r"""A slow thermal drift of the force on one axis over the log.

    .. math:: F_j(t) = a \left(1 - e^{-t / \tau}\right)

    with ``t`` the log time (the drift starts with the log, e.g. with the motion that
    heats the coils). Defaults on z: ``a = 0.04 N``, ``tau = 5 s`` (0.035 N after a 10 s
    log): the magnets warming by ~0.4 K under the coils' dissipation change the field
    (NdFeB ~ -0.1 %/K) and so the force of the 92 N levitation current by ~0.04 %. No
    candidate depends on time alone (the air-mount coupling follows the measured pose).

    Args:
        amplitude: ``a`` [N] (or N m on a rotation).
        time_constant: ``tau`` [s] (> 0).
        axis: the drifting axis (default z).
    """

    name = "slow_force_drift"
    defaults = {"amplitude": 0.04, "time_constant": 5.0, "axis": "z"}
    checks = {"time_constant": positive_number, "axis": named_axis}

    def force(self, state: LoopState) -> Tensor:
        t = state.t.to(DTYPE)
        drift = self.amplitude * (1.0 - torch.exp(-t / self.time_constant))
        out = torch.zeros_like(state.position)
        index = torch.tensor([AXIS_NAMES.index(self.axis)])
        return out.index_add(-1, index, drift.expand(out.shape[:-1]).unsqueeze(-1))


class PositionDependentForce(DynamicEffect):
    r"""Cable-slab spring in the plane, optionally a smooth z bump in x, y.

    .. math::
        F_x = -k_x (x - x_0), \quad F_y = -k_y (y - y_0), \quad
        F_z = A \exp\!\left(-\frac{(x - x_b)^2 + (y - y_b)^2}{2 \sigma^2}\right)

    The umbilical (cable slab with power, cooling and sensor lines) pulls the translator
    back to where the slab is relaxed. Defaults ``k_x = k_y = 10 N/m`` about the stage
    centre (55 mm, 55 mm): a 0.4 N pull at 40 mm from it, the stiffness of a flat cable
    loop of this size. The in-plane force is static (no candidate models it: the learned
    static model is z-only, eddy drag follows v). The z bump (default off, ``A = 0``) is a
    local static z force of no candidate's form (e.g. a ferromagnetic insert under the
    coil top).

    Args:
        stiffness_x, stiffness_y: ``k_x, k_y`` [N/m].
        center_x, center_y: ``x_0, y_0`` [m].
        bump_amplitude: ``A`` [N]. bump_center: ``(x_b, y_b)`` [m]. bump_width: ``sigma``
            [m] (> 0).
    """

    name = "position_dependent_force"
    defaults = {
        "stiffness_x": 10.0,
        "stiffness_y": 10.0,
        "center_x": 0.055,
        "center_y": 0.055,
        "bump_amplitude": 0.0,
        "bump_center": (0.035, 0.035),
        "bump_width": 0.01,
    }
    checks = {"bump_center": _point, "bump_width": positive_number}

    def force(self, state: LoopState) -> Tensor:
        q = state.position
        fx = -self.stiffness_x * (q[..., _X] - self.center_x)
        fy = -self.stiffness_y * (q[..., _Y] - self.center_y)
        r2 = (q[..., _X] - self.bump_center[0]) ** 2 + (q[..., _Y] - self.bump_center[1]) ** 2
        fz = self.bump_amplitude * torch.exp(-r2 / (2.0 * self.bump_width**2))
        zero = torch.zeros_like(fx)
        return torch.stack([fx, fy, fz, zero, zero, zero], dim=-1)


class FlexibleMode(SensorEffect):
    r"""A lightly damped flexible mode above the loop bandwidth, seen by the sensor.

    The metrology mirror sits on a flexible part of the translator: besides the rigid
    body it moves by the modal displacement the commanded force excites,

    .. math::
        x_f = G_f(s)\, u_{cmd,src}, \qquad
        G_f(s) = \frac{1}{m_f (s^2 + 2 \zeta \omega_n s + \omega_n^2)},

    added to the measured axis (``m_f`` the effective modal mass: modal mass over the
    mode shape at actuator times sensor). Discretised exactly for the held command: the
    sampled step response ``s(t) = [1 - e^{-zeta w t} (cos w_d t + zeta / sqrt(1 - zeta^2)
    sin w_d t)] / (m_f w^2)`` differenced, ``h[n] = s(n T_s) - s((n - 1) T_s)``,
    ``h[0] = 0``: the sensor at sample k sees commands up to k - 1 only (causal as a
    sensor effect must be). Its static part ``u / (m_f w^2)`` is a deflection (on z the
    92 N levitation force sags the mirror by a constant 15 um at the defaults, which the
    loop absorbs).

    Args:
        frequency: ``f_n`` [Hz] (> 0), default 40 Hz (4.2x the 9.5 Hz bandwidth, above
            the 29 Hz phase crossover; a mirror-block / sensor-bracket mode).
        damping: ``zeta`` (0 < zeta < 1), default 0.02 (a bolted steel/ceramic joint).
        modal_mass: ``m_f`` [kg] (> 0), default 100 kg (~11x the 9.4 kg translator: a
            small participation of the sensor bracket). With the default 9.5 Hz
            controller the peak of ``|C S G_f|`` is 0.35 (small-gain stable, and the
            simulator's fixed-point passes contract), the closed-loop mode sits at
            40.3 Hz with zeta = 0.017 and the modulus margin stays 0.51.
        axis: the measured axis, default x: the scans' ``m a`` pulses excite the mode,
            and the in-plane command has no static part (on z, see above).
        source_axis: the driving command's axis (default: the measured one).

    ``history_samples`` spans the impulse response's decay to 1e-16 (~15 000 samples at
    the defaults). The dense per-step loop (:mod:`napas_gpt.sim.dense`) cannot run it: at
    its first sample it has no earlier command to give a sensor effect, so the effect
    raises there; the fixed-point solver (the default) contracts with it (see
    ``modal_mass``).
    """

    name = "flexible_mode"
    defaults = {
        "frequency": 40.0,
        "damping": 0.02,
        "modal_mass": 100.0,
        "axis": "x",
        "source_axis": None,
    }
    checks = {
        "frequency": positive_number,
        "damping": _damping_ratio,
        "modal_mass": positive_number,
        "axis": named_axis,
        # None: the measured axis (set in __init__).
        "source_axis": lambda value, name, where: (
            None if value is None else named_axis(value, name, where)
        ),
    }

    def __init__(self, **values: Any) -> None:
        super().__init__(**values)
        if self.source_axis is None:
            self.source_axis = self.axis

    def history_samples(self, ts: float) -> int:
        decay = _float(self.damping) * 2.0 * math.pi * _float(self.frequency) * ts
        return 2 + math.ceil(-math.log(_TAIL) / decay)

    def static_compliance(self) -> Tensor:
        """``G_f(0) = 1 / (m_f w_n^2)`` [m/N]."""
        omega = 2.0 * math.pi * _value(self.frequency)
        return 1.0 / (_value(self.modal_mass) * omega**2)

    def kernel(self, ts: float, n_samples: int) -> Tensor:
        """ZOH impulse response ``h`` (n,) of ``u -> x_f`` [m/N] (class docstring)."""
        n = min(self.history_samples(ts), max(int(n_samples), 1))
        omega = 2.0 * math.pi * _value(self.frequency)
        zeta = _value(self.damping)
        root = torch.sqrt(1.0 - zeta**2)
        t = torch.arange(n, dtype=DTYPE) * ts
        decay = torch.exp(-zeta * omega * t)
        wd_t = omega * root * t
        step = 1.0 - decay * (torch.cos(wd_t) + zeta / root * torch.sin(wd_t))
        step = step * self.static_compliance()
        return torch.cat([step[:1] * 0.0, step[1:] - step[:-1]])

    def measurement_error(self, state: LoopState) -> Tensor:
        u = state.command[..., AXIS_NAMES.index(self.source_axis)].unsqueeze(-1)
        # The sample-k reading sees commands up to k - 1 only (h[0] = 0): shift by one so
        # the current command (not yet computed when the sensor is read) is never touched.
        previous = torch.cat([u[:, :1], u[:, :-1]], dim=1)
        if not bool(torch.isfinite(previous[:, :1]).all()):  # the dense loop's first sample
            raise NapasError(
                f"{self.where}: no finite command before the first sample (the dense "
                "per-step loop cannot run a command-driven sensor effect); use the "
                "fixed-point method"
            )
        h = self.kernel(state.ts, u.shape[1])[1:]
        x_f = _causal_filter(previous, h, self.static_compliance())
        return on_axis(x_f[..., 0], self.axis, state.position)


class ColouredSensorNoise(SensorEffect):
    r"""Coloured (1/f-like) measurement noise: a sum of first-order (AR(1)) processes.

    .. math::
        n_j[k] = \sum_{c=1}^{C} x_{c,j}[k], \qquad
        x_c[k] = a_c x_c[k-1] + \sigma_c \sqrt{1 - a_c^2}\, \xi_c[k], \quad
        a_c = e^{-2 \pi f_c T_s}, \ \sigma_c = \sigma / \sqrt{C}

    each started from its stationary distribution (exact discretisation of an
    Ornstein-Uhlenbeck process with corner ``f_c``). Equal variances at log-spaced corners
    sum to a PSD ~ 1/f between the lowest and highest corner (flat below, ~1/f^2 above):
    refractive-index fluctuations of the air in the beam paths (turbulence, temperature
    gradients), ~1e-8 over a ~0.3 m path = 3 nm rms, mostly at low frequency, on top of
    the plant's white 5 nm.

    Seeding: the effect cannot see :func:`~napas_gpt.sim.loop.simulate`'s ``seed``; it has
    its own ``seed`` (numpy ``SeedSequence([seed, b])`` per batch element ``b``, or one
    stream for all with ``shared=True``), so pass e.g. the simulation seed to make a run
    reproducible. The noise is a function of the sample index ``round(t / T_s)`` (times
    must be >= 0), so a sub-window of the log (the dense loop) sees the same values.

    Args:
        rms: ``sigma`` [m] (>= 0) total std on each axis, default 3 nm.
        corner_frequencies: ``f_c`` [Hz] (> 0), default (0.1, 1, 10, 100).
        axes: noisy axes (default x, y, z).
        seed: the noise's seed (int >= 0).
        shared: one realisation for every batch element.
    """

    name = "coloured_sensor_noise"
    defaults = {
        "rms": 3e-9,
        "corner_frequencies": (0.1, 1.0, 10.0, 100.0),
        "axes": ("x", "y", "z"),
        "seed": 0,
        "shared": False,
    }
    checks = {
        "rms": nonnegative_number,
        "corner_frequencies": _frequencies,
        "axes": named_axes,
        "seed": _seed,
        "shared": flag,
    }

    def __init__(self, **values: Any) -> None:
        super().__init__(**values)
        self._cache: dict[tuple[int, float], np.ndarray] = {}

    def unit_noise(self, stream: int, n_samples: int, ts: float) -> np.ndarray:
        """Unit-std noise (n_samples, len(axes)) of stream ``stream`` (prefix-consistent)."""
        key = (int(stream), float(ts))
        cached = self._cache.get(key)
        if cached is not None and cached.shape[0] >= n_samples:
            return cached[:n_samples]
        n_c, n_a = len(self.corner_frequencies), len(self.axes)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(stream)]))
        start = rng.standard_normal((n_c, n_a))
        xi = rng.standard_normal((n_samples, n_c, n_a))
        a = np.exp(-2.0 * math.pi * np.asarray(self.corner_frequencies) * ts)
        # x[k] = a x[k-1] + sqrt(1 - a^2) xi[k] from x[0] = start: one lfilter per corner.
        total = np.zeros((n_samples, n_a))
        for c in range(n_c):
            drive = math.sqrt(1.0 - a[c] ** 2) * xi[:, c]
            drive[0] = start[c]
            total += scipy.signal.lfilter([1.0], [1.0, -a[c]], drive, axis=0)
        total /= math.sqrt(n_c)
        self._cache[key] = total
        return total

    def measurement_error(self, state: LoopState) -> Tensor:
        t = state.t.detach().cpu().numpy().astype(np.float64)
        index = np.rint(t / state.ts).astype(np.int64)
        if index.size and index.min() < 0:
            raise NapasError(f"{self.where}: sample times must be >= 0, got {t.min():g} s")
        n_needed = int(index.max()) + 1 if index.size else 0
        rows = [
            self.unit_noise(0 if self.shared else b, n_needed, state.ts)[index]
            for b in range(state.batch)
        ]
        unit = torch.as_tensor(np.stack(rows), dtype=DTYPE)  # (B, T, n_axes)
        out = torch.zeros_like(state.position)
        columns = torch.tensor([AXIS_NAMES.index(a) for a in self.axes])
        return out.index_copy(-1, columns, self.rms * unit)
