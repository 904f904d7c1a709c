r"""Loop candidates: forces from the motion and the commands, and the sensor error.

The dynamic candidates (eddy damping, force crosstalk, actuator delay, gain error) write
their basis once, as a function of :class:`~napas_gpt.gap.terms.LoopSignals` (numpy on
the logged signals for the fit, torch on the simulator's state for the re-simulation);
the sensor candidate is evaluated along the logged positions (its phase runs far above
Nyquist, so only the measured, nanometre-accurate position gives it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.signals import fractional_delay
from napas_gpt.effects import parse_axes, parse_axis
from napas_gpt.errors import NapasError
from napas_gpt.gap.signals import Signals, zero_phase_lowpass
from napas_gpt.gap.terms import (
    Basis,
    Candidate,
    LoopSignals,
    period_search,
    place_columns,
    place_offset,
    value_range,
)

__all__ = ["ActuatorDelay", "EddyDamping", "ForceCrosstalk", "GainError", "SensorPeriodicError"]

AXES = AXIS_NAMES
_Z = AXIS_NAMES.index("z")


class _DynamicCandidate(Candidate):
    """A force candidate evaluated in the loop (its basis is a function of the loop state)."""

    kind = "dynamic"
    exogenous = False


class EddyDamping(_DynamicCandidate):
    r"""Eddy-current forces from the magnets moving over conductive coil-array parts.

    .. math::
        F_a = -\left(c_a + c_{3,a} s^2\right) \dot q_a \ (a \in \text{axes}), \qquad
        F_z \mathrel{+}= c_L s^2, \qquad s^2 = \dot x^2 + \dot y^2

    damping opposing the velocity [c_a in N s/m] (in-plane drag, and z damping of the
    tracking-error motion) and, for a thin conducting sheet, a lift growing with the
    squared in-plane speed s [c_L in N s^2/m^2] (thin-sheet model: drag ``c s``, lift
    ``c s^2 / w`` for speeds s well below the sheet's characteristic speed w). Fitted with
    the velocity of the measured pose (:attr:`Signals.vel`: the z damping acts on the
    tracking-error motion, which the reference lacks); re-simulated with the sim's own.

    The cubic term [c_3 in N s^3/m^3, either sign] on the ``cubic`` axes (default x, y)
    is the next odd term of a drag that is not linear in the speed, isotropic in the
    plane (it follows the speed s, not each axis' own velocity): a thin sheet's drag
    saturates towards w (``c_3 < 0``), an air or cable drag grows like ``s v``
    (``c_3 > 0``). Without it such a drag leaves a misfit that hides smaller effects on
    the same axis (an amplifier lag, a delay). It is not fitted on z, whose velocity is
    the tracking error's alone.
    """

    name = "eddy_damping"
    # Eddy currents dissipate (c_a >= 0) and a conducting sheet repels (c_L >= 0).
    nonnegative = (
        "damping_x",
        "damping_y",
        "damping_z",
        "damping_rx",
        "damping_ry",
        "damping_rz",
        "lift_z",
    )
    # The cubic drag is a shape correction: named only where the speeds vary enough.
    optional = ("cubic_x", "cubic_y")

    def __init__(
        self,
        *,
        axes: Sequence[str] = ("x", "y", "z"),
        lift: bool = True,
        cubic: Sequence[str] = ("x", "y"),
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        self.axes = parse_axes(axes, f"{self.where}")
        self.lift = bool(lift)
        cubic_axes = parse_axes(cubic, self.where) if len(cubic) else []
        self.cubic = [a for a in cubic_axes if a in self.axes]

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = [f"damping_{AXES[a]}" for a in self.axes]
        names += [f"cubic_{AXES[a]}" for a in self.cubic]
        return names + (["lift_z"] if self.lift else [])

    def loop_basis(self, signals: LoopSignals, nonlinear: Mapping[str, float]) -> tuple[Any, None]:
        v = signals.velocity
        entries = [(a, -v[..., a]) for a in self.axes]
        speed2 = v[..., 0] ** 2 + v[..., 1] ** 2
        entries += [(a, -speed2 * v[..., a]) for a in self.cubic]
        if self.lift:
            entries.append((_Z, speed2))
        return place_columns(v, entries), None


class ForceCrosstalk(_DynamicCandidate):
    r"""Force crosstalk: a force on ``targets`` proportional to the commanded ``sources``.

    .. math:: F_z = \kappa_x F_{x,\mathrm{cmd}} + \kappa_y F_{y,\mathrm{cmd}}
       \quad (F_\mathrm{cmd} = f_{fb} + f_{ff}, \kappa \text{ dimensionless})

    e.g. commutation imperfection that leaks in-plane force into z.
    """

    name = "force_crosstalk"

    def __init__(
        self,
        *,
        targets: Sequence[str] = ("z",),
        sources: Sequence[str] = ("x", "y"),
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.targets = parse_axes(targets, where)
        self.sources = parse_axes(sources, where)
        if set(self.targets) & set(self.sources):
            raise NapasError(f"{where}: targets and sources must differ")

    def _pairs(self) -> list[tuple[int, int]]:
        return [(t, s) for t in self.targets for s in self.sources]

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"{AXES[t]}_from_{AXES[s]}" for t, s in self._pairs()]

    def loop_basis(self, signals: LoopSignals, nonlinear: Mapping[str, float]) -> tuple[Any, None]:
        u = signals.command
        return place_columns(u, [(t, u[..., s]) for t, s in self._pairs()]), None


class ActuatorDelay(_DynamicCandidate):
    r"""Actuator / computation delay on the whole commanded wrench.

    .. math:: F_\mathrm{applied}(t) = F_\mathrm{cmd}(t - \tau),\quad
        \Delta F = F_\mathrm{cmd}(t - \tau) - F_\mathrm{cmd}(t)

    A fixed offset (gain 1) for a given delay; :math:`\tau` [s] is found by a bounded 1-D
    search in ``delay_range``. Fractional delays are the shared delay operator
    :func:`napas_gpt.data.signals.fractional_delay` (linear interpolation between samples,
    the first sample held before the start).
    """

    name = "actuator_delay"

    def __init__(
        self,
        *,
        delay_range: Sequence[float] = (0.0, 0.005),
        axes: Sequence[str] = AXES,
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.delay_range = value_range(delay_range, where, "delay_range")
        if self.delay_range[0] < 0:
            raise NapasError(f"{where}: delay_range must be >= 0 s, got {delay_range}")
        self.axes = parse_axes(axes, where)

    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        return {"delay": self.delay_range}

    def nonlinear_grid(self, name: str) -> FloatArray:
        return np.linspace(*self.delay_range, 41)

    def history_samples(self, nonlinear: Mapping[str, float], fs: float) -> int:
        return int(math.floor(float(nonlinear["delay"]) * fs)) + 2

    def loop_basis(self, signals: LoopSignals, nonlinear: Mapping[str, float]) -> tuple[Any, Any]:
        u = signals.command
        delayed = fractional_delay(u, float(nonlinear["delay"]) * signals.fs, dim=-2)
        return place_columns(u, []), place_offset(delayed - u, self.axes)


class GainError(_DynamicCandidate):
    r"""Actuator gain error on the commanded wrench of ``axes`` (default z).

    .. math:: F_{a,\mathrm{applied}} = (1 + \varepsilon_a) F_{a,\mathrm{cmd}},\quad
        \Delta F_a = \varepsilon_a F_{a,\mathrm{cmd}}

    On z the command carries the gravity compensation m g, so a gain error shows mostly
    as a constant force gap (held by the integrator, invisible in the tracking error).
    """

    name = "gain_error"

    def __init__(
        self,
        *,
        axes: Sequence[str] = ("z",),
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        self.axes = parse_axes(axes, f"{self.where}")

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"gain_error_{AXES[a]}" for a in self.axes]

    def loop_basis(self, signals: LoopSignals, nonlinear: Mapping[str, float]) -> tuple[Any, None]:
        u = signals.command
        return place_columns(u, [(a, u[..., a]) for a in self.axes]), None


class SensorPeriodicError(Candidate):
    r"""Periodic position-measurement error (interferometer nonlinearity).

    .. math:: s_a = \sum_{h=1}^{H} \alpha_{ab,h} \cos(2\pi h\, q_b / \lambda)
                  + \beta_{ab,h} \sin(2\pi h\, q_b / \lambda)

    an error [m] on the measured axis ``a``, periodic in the position ``q_b`` of a source
    axis ``b`` with the interferometer's period :math:`\lambda` (He-Ne: lambda/2 = 316.4 nm
    for a single pass, lambda/4 for a double pass). ``pairs`` lists the (measured, source)
    axes, by default the folded z beam z <- x, z <- y (its optical path changes with the
    in-plane motion). The source position is the measured one low-passed (zero phase) at
    ``source_lowpass_hz``: the stage's true motion lies well below it while the white
    sensor noise (5 nm = 0.1 rad of phase at 316 nm) is cut by ~3x; for a direct pair
    (x <- x) it also keeps the regression off the very noise that is in the gap.

    It enters as a *measurement*, not a force: its equivalent force is
    :math:`m_a \ddot s_a`. At scan speeds it runs far above Nyquist, so the phase must come
    from the *measured* source position (nanometre-accurate), not from the reference;
    re-simulation injects it along the logged positions for the same reason. The period
    must be known (sub-ppm over a stroke of 10^5 periods); set ``period`` to your sensor's,
    or ``period: null`` with ``period_range`` for a coarse (mm-scale encoder) search.
    """

    name = "sensor_periodic_error"
    kind = "sensor"
    enters = "measurement"

    def __init__(
        self,
        *,
        pairs: Sequence[Sequence[str]] = (("z", "x"), ("z", "y")),
        period: float | None = 316.4e-9,
        period_range: Sequence[float] = (0.5e-3, 5e-3),
        harmonics: int = 2,
        source_lowpass_hz: float = 100.0,
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.source_lowpass_hz = float(source_lowpass_hz)
        try:
            self.pairs = [(parse_axis(m, where), parse_axis(src, where)) for m, src in pairs]
        except NapasError:  # a well-formed pair with a bad axis: parse_axis names it
            raise
        except (TypeError, ValueError):
            raise NapasError(
                f"{where}: pairs must be [[measured_axis, source_axis], ...], got {pairs!r}"
            ) from None
        if not self.pairs:
            raise NapasError(f"{where}: pairs must not be empty")
        self.period, self.period_range, self.harmonics = period_search(
            period, period_range, harmonics, where, "period"
        )

    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        return {} if self.period is not None else {"period": self.period_range}

    def nonlinear_grid(self, name: str) -> FloatArray:
        return np.geomspace(*self.period_range, 49)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = []
        for a, b in self.pairs:
            for h in range(1, self.harmonics + 1):
                names += [f"cos_{h}_{AXES[a]}_from_{AXES[b]}", f"sin_{h}_{AXES[a]}_from_{AXES[b]}"]
        return names

    def _period(self, nonlinear: Mapping[str, float]) -> float:
        return self.period if self.period is not None else float(nonlinear["period"])

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        period = self._period(nonlinear)
        k = 2.0 * math.pi / period
        entries = []
        for a, b in self.pairs:
            source = signals.q[:, b]
            if self.source_lowpass_hz > 0:
                source = zero_phase_lowpass(source, self.source_lowpass_hz, signals.fs, 4)
            # Reduce the phase modulo one period in float64 before the trig functions.
            p = np.mod(source, period)
            for h in range(1, self.harmonics + 1):
                entries += [(a, np.cos(h * k * p)), (a, np.sin(h * k * p))]
        return Basis(place_columns(signals.q, entries), self.basis_names(nonlinear))

    def parameters(self, theta: Sequence[float], nonlinear: Mapping[str, float]) -> dict:
        params = super().parameters(theta, nonlinear)
        params["period"] = self._period(nonlinear)
        th = np.asarray(theta, dtype=np.float64).reshape(len(self.pairs), self.harmonics, 2)
        for i, (a, b) in enumerate(self.pairs):
            for h in range(self.harmonics):
                params[f"amplitude_{h + 1}_{AXES[a]}_from_{AXES[b]}"] = float(np.hypot(*th[i, h]))
        return params
