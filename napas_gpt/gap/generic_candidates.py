r"""Generic (nuisance) terms: what any real log shows that no physical effect has to explain.

A named effect of the library is a physical story; a generic term is a smooth, low-order
description of a gap that a real machine always has some of, and which a named effect must
*beat* to be selected (:mod:`napas_gpt.gap.selection`). They are fitted alongside the
library in the same forward selection; what only a generic term explains is reported as a
*generic finding* ("mass error on x +2.1 %", "learned static map error on z, 0.12 N rms"),
never as a library effect, and it leaves the axis' verdict ``unexplained``.

All enter as plant forces and are exogenous (evaluated once along the logged signals):

``offset``
    a constant force/torque per axis [N, N m] (a load, a bias of the current sensing);
``drift``
    a slow polynomial in time per axis, :math:`\sum_{k=1}^{d} \theta_k (t / \tau)^k` with
    ``tau = time_scale_s`` (thermal drift of a force constant, a creeping cable slab);
``mass_error``
    :math:`-\Delta m_a \ddot r_a` per axis: the inertial force of a mass or inertia
    error [kg, kg m^2] (a payload: the real stage is :math:`\Delta m` heavier than the
    feedforward and the decoupling assume; ``r`` is the reference, which the stage follows
    to within microns);
``position``
    :math:`-k_a (q_a - c_a)` on x and y [N/m] (a cable-slab spring, a magnetic stiffness);
``static_map``
    on z, a smooth x-y polynomial (Legendre, total degree 1..``degree``) of the coil-frame
    position over the stage range: the learned static map's own error along the path
    (the GP's residual), which on a real machine is usually the largest gap of all.

The bases use fixed scales (seconds, the stage range), never a log's own range, so the
coefficients fitted on one log mean the same on another.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.polynomial import legendre

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.geometry import translator_in_coil_frame
from napas_gpt.effects import parse_axes, parse_axis
from napas_gpt.errors import NapasError, positive_number
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.terms import GENERIC_KIND, Basis, Candidate, place_columns
from napas_gpt.sim.trajectory import DEFAULT_STAGE_RANGE

__all__ = [
    "GENERIC",
    "GenericCandidate",
    "MassError",
    "Offset",
    "PositionStiffness",
    "StaticMapError",
    "TimeDrift",
    "default_generic",
]


class GenericCandidate(Candidate):
    """Base of the generic terms: ``kind = "generic"``, a force, exogenous, per axis.

    ``axes`` selects the axes it acts on. :meth:`finding` turns a fit into the readable
    generic finding of one axis.
    """

    kind = GENERIC_KIND
    enters = "force"
    exogenous = True
    #: What the finding is called in a report.
    label = "generic term"

    #: Parts whose columns are kept (:meth:`basis`): the training, held-out and test parts.
    CACHED_PARTS = 8

    def __init__(self, *, axes: Sequence[str] | str = AXIS_NAMES, **switches: Any) -> None:
        super().__init__(**switches)
        self.axes = parse_axes(axes, self.where)
        self._columns: dict[int, tuple[Signals, list[tuple[int, FloatArray]]]] = {}

    def columns_per_axis(self, signals: Signals) -> list[tuple[int, FloatArray]]:
        """``[(axis, column (T,)), ...]`` of the basis."""
        raise NotImplementedError

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        # A generic term has no nonlinear parameter, so its columns depend on the part
        # alone; the selection asks for them many times (the static-map term evaluates the
        # learned map five times per call), so they are kept per part.
        cached = self._columns.get(id(signals))
        if cached is None or cached[0] is not signals:
            if len(self._columns) >= self.CACHED_PARTS:
                self._columns.pop(next(iter(self._columns)))
            cached = (signals, self.columns_per_axis(signals))
            self._columns[id(signals)] = cached
        return Basis(place_columns(signals.q, cached[1]), self.basis_names(nonlinear))

    def axis_of_columns(self) -> list[int]:
        """The axis of each basis column (same order as :meth:`basis_names`)."""
        raise NotImplementedError

    def finding(
        self, axis: int, theta: FloatArray, signals: Signals, force_rms: float
    ) -> dict[str, Any]:
        """``{"term", "axis", "text", "force_rms", <values>}`` for the columns on ``axis``."""
        unit = "N" if axis < 3 else "N m"
        return {
            "term": self.name,
            "axis": AXIS_NAMES[axis],
            "text": f"{self.label} on {AXIS_NAMES[axis]}, {force_rms:.3g} {unit} rms",
            "force_rms": force_rms,
        }


class Offset(GenericCandidate):
    """A constant force/torque per axis [N, N m]."""

    name = "offset"
    label = "constant force"

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"offset_{AXIS_NAMES[a]}" for a in self.axes]

    def axis_of_columns(self) -> list[int]:
        return list(self.axes)

    def columns_per_axis(self, signals: Signals) -> list[tuple[int, FloatArray]]:
        one = np.ones(len(signals))
        return [(a, one) for a in self.axes]

    def finding(self, axis, theta, signals, force_rms):  # type: ignore[no-untyped-def]
        out = super().finding(axis, theta, signals, force_rms)
        value = float(theta[0])
        unit = "N" if axis < 3 else "N m"
        out.update(value=value, text=f"constant force on {AXIS_NAMES[axis]}, {value:+.3g} {unit}")
        return out


class TimeDrift(GenericCandidate):
    r"""Slow drift per axis, :math:`\sum_{k=1}^{d} \theta_k (t/\tau)^k` [N]."""

    name = "drift"
    label = "slow drift"

    def __init__(self, *, degree: int = 2, time_scale_s: float = 10.0, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if int(degree) < 1:
            raise NapasError(f"{self.where}: degree must be >= 1, got {degree}")
        self.degree = int(degree)
        self.time_scale = positive_number(time_scale_s, "time_scale_s", self.where)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"drift_{AXIS_NAMES[a]}_t{k}" for a in self.axes for k in range(1, self.degree + 1)]

    def axis_of_columns(self) -> list[int]:
        return [a for a in self.axes for _ in range(self.degree)]

    def columns_per_axis(self, signals: Signals) -> list[tuple[int, FloatArray]]:
        s = (signals.t - signals.t[0]) / self.time_scale
        return [(a, s**k) for a in self.axes for k in range(1, self.degree + 1)]

    def finding(self, axis, theta, signals, force_rms):  # type: ignore[no-untyped-def]
        out = super().finding(axis, theta, signals, force_rms)
        # Mean rate over the log: (F(T) - F(0)) / T.
        duration = float(signals.t[-1] - signals.t[0])
        s_end = duration / self.time_scale
        change = float(sum(th * s_end ** (k + 1) for k, th in enumerate(theta)))
        rate = change / duration if duration > 0 else 0.0
        unit = "N" if axis < 3 else "N m"
        out.update(
            rate=rate,
            text=f"slow drift on {AXIS_NAMES[axis]}, {rate:+.3g} {unit}/s "
            f"({force_rms:.3g} {unit} rms)",
        )
        return out


class MassError(GenericCandidate):
    r"""Mass / inertia error: :math:`-\Delta m_a \ddot r_a` [kg, kg m^2] per axis
    (:math:`\Delta m > 0`: the real stage is heavier than the model)."""

    name = "mass_error"
    label = "mass error"

    def __init__(self, *, axes: Sequence[str] | str = ("x", "y", "z"), **kwargs: Any) -> None:
        super().__init__(axes=axes, **kwargs)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"delta_m_{AXIS_NAMES[a]}" for a in self.axes]

    def axis_of_columns(self) -> list[int]:
        return list(self.axes)

    def columns_per_axis(self, signals: Signals) -> list[tuple[int, FloatArray]]:
        return [(a, -signals.ref_acc[:, a]) for a in self.axes]

    def finding(self, axis, theta, signals, force_rms):  # type: ignore[no-untyped-def]
        out = super().finding(axis, theta, signals, force_rms)
        dm, m = float(theta[0]), float(signals.masses[axis])
        unit = "kg" if axis < 3 else "kg m^2"
        out.update(
            delta_mass=dm,
            relative=dm / m,
            text=f"mass error on {AXIS_NAMES[axis]} {100 * dm / m:+.2g} % "
            f"({dm:+.3g} {unit} on {m:.3g} {unit})",
        )
        return out


class PositionStiffness(GenericCandidate):
    r"""Position-dependent force :math:`-k_a (q_a - c_a)` [N/m] on x and y."""

    name = "position"
    label = "position-dependent force"

    def __init__(self, *, axes: Sequence[str] | str = ("x", "y"), **kwargs: Any) -> None:
        super().__init__(axes=axes, **kwargs)
        centre = [0.5 * (lo + hi) for lo, hi in DEFAULT_STAGE_RANGE]
        self.centre = {0: centre[0], 1: centre[1]}

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"stiffness_{AXIS_NAMES[a]}" for a in self.axes]

    def axis_of_columns(self) -> list[int]:
        return list(self.axes)

    def columns_per_axis(self, signals: Signals) -> list[tuple[int, FloatArray]]:
        return [(a, -(signals.ref[:, a] - self.centre.get(a, 0.0))) for a in self.axes]

    def finding(self, axis, theta, signals, force_rms):  # type: ignore[no-untyped-def]
        out = super().finding(axis, theta, signals, force_rms)
        k = float(theta[0])
        out.update(
            stiffness=k,
            text=f"position-dependent force on {AXIS_NAMES[axis]}, stiffness {k:+.3g} N/m "
            f"({force_rms:.3g} N rms)",
        )
        return out


class StaticMapError(GenericCandidate):
    r"""The learned static map's error on z: a smooth x-y polynomial of the coil-frame position.

    .. math:: \Delta F_z = \sum_{1 \le i + j \le d} \theta_{ij} P_i(\tilde u) P_j(\tilde v)

    with Legendre polynomials :math:`P` of the coil-frame position scaled to [-1, 1] over
    the stage range. Degree 3 (9 columns) resolves the map error on the scale of the
    stroke.

    With the learned map :math:`\hat F(w)` attached (:meth:`attach`; the diagnosis does
    this with the sim's static model), three more columns describe an error *of the map
    itself*, which also transfers to a path in another region of the stroke:

    .. math:: \theta_s \hat F + \theta_x \partial_x \hat F + \theta_y \partial_y \hat F

    a scale error and an x / y shift of what was learned (a ripple learned with the wrong
    amplitude or phase), the derivatives by central differences of ``shift_step`` [m].
    """

    name = "static_map"
    label = "learned static map error"

    def __init__(
        self,
        *,
        degree: int = 3,
        axis: str = "z",
        map_terms: bool = True,
        shift_step: float = 1e-4,
        **kwargs: Any,
    ) -> None:
        super().__init__(axes=(axis,), **kwargs)
        self.map_terms = bool(map_terms)
        self.shift_step = positive_number(shift_step, "shift_step", self.where)
        self.static_model: Any = None
        self.axis = parse_axis(axis, self.where)
        if int(degree) < 1:
            raise NapasError(f"{self.where}: degree must be >= 1, got {degree}")
        self.degree = int(degree)
        self.powers = [
            (i, j) for d in range(1, self.degree + 1) for i in range(d + 1) for j in [d - i]
        ]
        (x0, x1), (y0, y1) = DEFAULT_STAGE_RANGE
        self.scale = ((0.5 * (x0 + x1), 0.5 * (x1 - x0)), (0.5 * (y0 + y1), 0.5 * (y1 - y0)))

    def attach(self, static_model: Any) -> None:
        """Use the learned map ``w (T x 8) -> F (T,)`` [N] for the map-error columns."""
        self.static_model = static_model
        self._columns.clear()

    @property
    def _with_map(self) -> bool:
        return self.map_terms and self.static_model is not None

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = [f"P{i}(u)P{j}(v)" for i, j in self.powers]
        return names + (["map_scale", "map_shift_x", "map_shift_y"] if self._with_map else [])

    def axis_of_columns(self) -> list[int]:
        return [self.axis] * len(self.basis_names({}))

    def columns_per_axis(self, signals: Signals) -> list[tuple[int, FloatArray]]:
        u, v = translator_in_coil_frame(signals.xy, signals.q_cm)
        (cu, hu), (cv, hv) = self.scale
        pu = legendre.legvander((u - cu) / hu, self.degree)
        pv = legendre.legvander((v - cv) / hv, self.degree)
        out = [(self.axis, pu[:, i] * pv[:, j]) for i, j in self.powers]
        if self._with_map:
            # The low-passed pose: a derivative of the map must not see the pose noise.
            w = np.concatenate([signals.xy, signals.q_cm], axis=1)
            h = self.shift_step

            def at(dx: float, dy: float) -> FloatArray:
                shifted = w.copy()
                shifted[:, 0] += dx
                shifted[:, 1] += dy
                return np.asarray(self.static_model(shifted), dtype=np.float64).reshape(-1)

            out += [
                (self.axis, at(0.0, 0.0)),
                (self.axis, (at(h, 0.0) - at(-h, 0.0)) / (2 * h)),
                (self.axis, (at(0.0, h) - at(0.0, -h)) / (2 * h)),
            ]
        return out

    def finding(self, axis, theta, signals, force_rms):  # type: ignore[no-untyped-def]
        out = super().finding(axis, theta, signals, force_rms)
        if self._with_map and len(theta) >= 3:
            scale, sx, sy = (float(t) for t in theta[-3:])
            out.update(
                map_scale=scale,
                map_shift_m=[sx, sy],
                text=f"learned static map error on {AXIS_NAMES[axis]}, {force_rms:.3g} N rms "
                f"(scale {100 * scale:+.2g} %, shift {1e6 * sx:+.3g} / {1e6 * sy:+.3g} um)",
            )
        return out


#: The generic terms, in report order.
GENERIC: dict[str, type[GenericCandidate]] = {
    cls.name: cls for cls in (Offset, TimeDrift, MassError, PositionStiffness, StaticMapError)
}


def default_generic() -> list[GenericCandidate]:
    """The generic terms with default settings."""
    return [cls() for cls in GENERIC.values()]


def finding_rms(values: FloatArray) -> float:
    """rms over the finite samples of a (T,) force column [N]."""
    good = values[np.isfinite(values)]
    return float(math.sqrt(np.mean(good**2))) if good.size else 0.0
