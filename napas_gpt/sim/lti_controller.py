r"""Any discrete LTI feedback controller per axis, pluggable into the closed-loop engine.

:class:`LTIAxisController` is one axis' ``f_fb = C(z) e`` given by coefficients -- second-
order sections (a cascade of biquads / notches), a transfer function in ``z^-1`` or a state
space -- with the interface the engine (:mod:`napas_gpt.sim.lifted`) and the loop analysis
of :mod:`napas_gpt.sim.control` use from an :class:`~napas_gpt.sim.control.AxisController`:
``state_space()``, ``num`` / ``den``, ``frequency_response``, ``fs``, ``ts``, ``order``,
``mass`` and ``bandwidth_hz`` (here the *computed* crossover ``|C P_d| = 1`` with the ZOH
double integrator of the nominal mass, nan if the loop has none).
:class:`LTIStageController` is six of them; it *is* a
:class:`~napas_gpt.sim.control.StageController`, so :func:`napas_gpt.sim.loop.simulate` and
:func:`napas_gpt.sim.replay.replay` run it unchanged, and its
:meth:`~LTIStageController.controller_meta` writes the coefficients into a log's
``meta.controller`` (:class:`~napas_gpt.data.controller_meta.ControllerMeta`).

Numerics. The engine runs the state space, never the polynomials:

* ``sos``: a cascade of per-section direct-form-II-transposed realisations, built from
  the sections themselves (no polynomial product), so a notch at 2-10 kHz keeps its
  precision at any rate; its frequency response is the product of the sections'.
* ``tf``: the observer canonical (DF2T) form of :meth:`AxisController.state_space`
  (trailing zero coefficients trimmed), the same realisation the design family uses.
* ``ss``: as given.

``num`` / ``den`` (``scipy.signal.sos2tf`` / ``ss2tf``) serve the polynomial tools
(:func:`~napas_gpt.sim.control.closed_loop_poles`, the engine's cache key) only. The
engine stacks the six axes' state spaces, so a stage pads lower-order axes with decoupled
states (uncontrollable and unobservable, distinct poles in ``[-0.5, 0]``); they change no
output.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.optimize
import scipy.signal
from numpy.typing import ArrayLike

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.controller_meta import ControllerMeta
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import (
    AxisController,
    ComplexArray,
    StageController,
    StateSpace,
    evaluate_z,
    observer_canonical,
    zoh_double_integrator,
)

__all__ = [
    "CONTROLLER_POLE_TOL",
    "LTIAxisController",
    "LTIStageController",
    "check_lti_stable",
    "closed_loop_state_poles",
    "crossover_hz",
]

#: A controller pole with ``|z| > 1 + CONTROLLER_POLE_TOL`` is unstable (integrators,
#: ``z = 1``, are fine: the loop closes them).
CONTROLLER_POLE_TOL = 1e-6


def _trim(num: ArrayLike, den: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``z^-1`` polynomials normalised to ``den[0] = 1``, trailing zeros dropped, equal length."""
    b = np.atleast_1d(np.asarray(num, dtype=np.float64))
    a = np.atleast_1d(np.asarray(den, dtype=np.float64))
    b, a = b / a[0], a / a[0]
    b = np.trim_zeros(b, "b") if np.any(b) else np.zeros(1)
    a = np.trim_zeros(a, "b")
    n = max(len(a), len(b))
    return np.pad(b, (0, n - len(b))), np.pad(a, (0, n - len(a)))


def _tf_state_space(num: ArrayLike, den: ArrayLike) -> StateSpace:
    """Observer canonical (DF2T) form, as :meth:`AxisController.state_space`."""
    return observer_canonical(*_trim(num, den))


def _series(first: StateSpace, second: StateSpace) -> StateSpace:
    """``second`` after ``first`` (the output of ``first`` drives ``second``)."""
    a1, b1, c1, d1 = first
    a2, b2, c2, d2 = second
    n1, n2 = a1.shape[0], a2.shape[0]
    a = np.zeros((n1 + n2, n1 + n2))
    a[:n1, :n1] = a1
    a[n1:, :n1] = b2 @ c1
    a[n1:, n1:] = a2
    b = np.vstack([b1, b2 @ d1])
    c = np.hstack([d2 @ c1, c2])
    return a, b, c, d2 @ d1


def _sos_state_space(sos: FloatArray) -> StateSpace:
    realisation: StateSpace = (np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.eye(1))
    for row in sos:
        realisation = _series(realisation, _tf_state_space(row[:3], row[3:]))
    return realisation


def crossover_hz(axis: Any, mass: float) -> float:
    """First frequency [Hz] where ``|C P_d| = 1`` (``P_d``: ZOH ``1/(m s^2)``), nan if none.

    Bracketed on a log grid from ``fs * 1e-6`` to just below Nyquist, refined with brentq.
    """
    fs = float(axis.fs)
    num_p, den_p = zoh_double_integrator(mass, fs)
    grid = np.logspace(math.log10(fs * 1e-6), math.log10(fs / 2.0), 2000, endpoint=False)

    def gain(f: Any) -> Any:
        z_inv = np.exp(-2j * np.pi * np.asarray(f, dtype=np.float64) / fs)
        return np.abs(axis.frequency_response(f) * evaluate_z(num_p, den_p, z_inv))

    with np.errstate(divide="ignore", invalid="ignore"):
        excess = np.log(gain(grid))
    finite = np.isfinite(excess)
    brackets = np.nonzero(finite[:-1] & finite[1:] & (np.diff(np.sign(excess)) != 0))[0]
    if not brackets.size:
        return math.nan
    i = int(brackets[0])
    return float(
        scipy.optimize.brentq(lambda f: float(np.log(gain(f))), grid[i], grid[i + 1], xtol=1e-12)
    )


def closed_loop_state_poles(axis: Any, mass: float) -> ComplexArray:
    """Eigenvalues of the axis' closed loop with the ZOH plant of ``mass``, from the state space.

    State ``[q, v, x_C]`` as :func:`napas_gpt.sim.lifted.closed_loop_matrices`; no
    polynomial is formed, so a high-order or notched controller keeps its precision.
    """
    a_c, b_c, c_c, d_c = axis.state_space()
    ts = 1.0 / float(axis.fs)
    bq, bv = ts**2 / (2.0 * mass), ts / mass
    dc = float(d_c[0, 0])
    n = 2 + a_c.shape[0]
    a = np.zeros((n, n))
    a[0, 0], a[0, 1], a[0, 2:] = 1.0 - bq * dc, ts, bq * c_c[0]
    a[1, 0], a[1, 1], a[1, 2:] = -bv * dc, 1.0, bv * c_c[0]
    a[2:, 0], a[2:, 2:] = -b_c[:, 0], a_c
    return np.linalg.eigvals(a)


@dataclass(frozen=True, eq=False)
class LTIAxisController:
    """One axis' discrete LTI controller ``f_fb = C(z) e`` (module docstring).

    Build it with :meth:`from_sos`, :meth:`from_tf`, :meth:`from_ss` or :meth:`from_axis`.

    Attributes:
        a, b, c, d: the realisation the engine runs (``x[k+1] = a x + b e``,
            ``u = c x + d e``).
        fs: sampling frequency [Hz].
        mass: the nominal mass / inertia its analysis uses [kg, kg m^2].
        num, den: the transfer function in ``z^-1`` (``den[0] = 1``), for polynomial tools.
        form: ``'sos'``, ``'tf'`` or ``'ss'``: what it was given as.
        coefficients: the given coefficients (sections (n x 6); ``(num, den)``; ``(A, B, C,
            D)``), as :class:`ControllerMeta` stores them.
        padding: decoupled states appended to reach a stage's common order.
    """

    a: FloatArray
    b: FloatArray
    c: FloatArray
    d: FloatArray
    fs: float
    mass: float
    num: FloatArray
    den: FloatArray
    form: str
    coefficients: Any
    padding: int = 0

    @classmethod
    def _make(
        cls,
        realisation: StateSpace,
        tf: tuple[FloatArray, FloatArray],
        fs: float,
        mass: float,
        form: str,
        coefficients: Any,
    ) -> LTIAxisController:
        a, b, c, d = (np.asarray(x, dtype=np.float64) for x in realisation)
        num, den = _trim(*tf)
        return cls(a, b, c, d, float(fs), float(mass), num, den, form, coefficients)

    @classmethod
    def from_sos(cls, sos: ArrayLike, fs: float, mass: float) -> LTIAxisController:
        """From second-order sections, rows ``[b0, b1, b2, a0, a1, a2]`` (scipy's layout)."""
        sections = np.atleast_2d(np.asarray(sos, dtype=np.float64))
        num, den = scipy.signal.sos2tf(sections)
        return cls._make(_sos_state_space(sections), (num, den), fs, mass, "sos", sections.copy())

    @classmethod
    def from_tf(cls, num: ArrayLike, den: ArrayLike, fs: float, mass: float) -> LTIAxisController:
        """From ``num`` / ``den`` polynomials in ``z^-1``."""
        b = np.asarray(num, dtype=np.float64)
        a = np.asarray(den, dtype=np.float64)
        return cls._make(_tf_state_space(b, a), (b, a), fs, mass, "tf", (b.copy(), a.copy()))

    @classmethod
    def from_ss(
        cls, a: ArrayLike, b: ArrayLike, c: ArrayLike, d: ArrayLike, fs: float, mass: float
    ) -> LTIAxisController:
        """From ``x[k+1] = A x + B e``, ``u = C x + D e`` (``A`` n x n, SISO)."""
        n = np.asarray(a, dtype=np.float64).size
        n = int(round(math.sqrt(n)))
        mats = (
            np.asarray(a, dtype=np.float64).reshape(n, n),
            np.asarray(b, dtype=np.float64).reshape(n, 1),
            np.asarray(c, dtype=np.float64).reshape(1, n),
            np.asarray(d, dtype=np.float64).reshape(1, 1),
        )
        if n:
            num, den = scipy.signal.ss2tf(*mats)
            tf = (num[0], den)
        else:
            tf = (mats[3][0], np.ones(1))
        return cls._make(mats, tf, fs, mass, "ss", tuple(m.copy() for m in mats))

    @classmethod
    def from_axis(cls, axis: AxisController, mass: float | None = None) -> LTIAxisController:
        """A design-family axis as a ``tf`` (the same DF2T realisation it runs)."""
        return cls.from_tf(axis.num, axis.den, axis.fs, axis.mass if mass is None else mass)

    @functools.cached_property
    def bandwidth_hz(self) -> float:
        """Crossover of ``C P_d`` with :attr:`mass` [Hz] (:func:`crossover_hz`; nan if none)."""
        return crossover_hz(self, self.mass)

    @property
    def ts(self) -> float:
        """Sampling time [s]."""
        return 1.0 / self.fs

    @property
    def order(self) -> int:
        """Number of states of the realisation (padding included)."""
        return int(self.a.shape[0])

    def state_space(self) -> StateSpace:
        """Discrete ``(A, B, C, D)``: ``x[k+1] = A x[k] + B e[k]``, ``u[k] = C x[k] + D e[k]``."""
        return self.a.copy(), self.b.copy(), self.c.copy(), self.d.copy()

    def poles(self) -> ComplexArray:
        """The controller's own poles (the padding's excluded)."""
        n = self.order - self.padding
        return np.linalg.eigvals(self.a[:n, :n]) if n else np.zeros(0, dtype=np.complex128)

    def frequency_response(self, freq_hz: ArrayLike) -> ComplexArray:
        """Discrete ``C(e^{j 2 pi f Ts})`` at ``freq_hz``, from the given form."""
        f = np.asarray(freq_hz, dtype=np.float64)
        z_inv = np.exp(-2j * np.pi * f / self.fs)
        if self.form == "sos":
            out = np.ones(f.shape, dtype=np.complex128)
            for row in self.coefficients:
                out = out * evaluate_z(row[:3], row[3:], z_inv)
            return out
        if self.form == "tf":
            return evaluate_z(self.num, self.den, z_inv)
        a, b, c, d = self.coefficients
        n = a.shape[0]
        if n == 0:
            return np.full(f.shape, d[0, 0], dtype=np.complex128)
        z = 1.0 / z_inv.reshape(-1)
        resolvent = z[:, None, None] * np.eye(n) - a
        x = np.linalg.solve(resolvent, np.broadcast_to(b, (z.size, n, 1)).astype(np.complex128))
        return ((c @ x)[:, 0, 0] + d[0, 0]).reshape(f.shape)

    def padded(self, order: int) -> LTIAxisController:
        """The same controller with decoupled states appended up to ``order`` (module docstring)."""
        extra = int(order) - self.order
        if extra <= 0:
            return self
        n = self.order
        a = np.zeros((order, order))
        a[:n, :n] = self.a
        a[n:, n:] = np.diag(-0.5 * np.arange(extra) / max(extra, 1))
        b = np.vstack([self.b, np.zeros((extra, 1))])
        c = np.hstack([self.c, np.zeros((1, extra))])
        return replace(self, a=a, b=b, c=c, padding=self.padding + extra)

    def meta_entry(self) -> Any:
        """This axis' entry in :class:`ControllerMeta`'s field of :attr:`form`."""
        if self.form == "sos":
            return tuple(tuple(float(v) for v in row) for row in self.coefficients)
        if self.form == "tf":
            return tuple(tuple(float(v) for v in x) for x in self.coefficients)
        return tuple(tuple(tuple(float(v) for v in row) for row in m) for m in self.coefficients)


@dataclass(frozen=True)
class LTIStageController(StageController):
    """Six :class:`LTIAxisController` s (x, y, z, rx, ry, rz) at one rate, a StageController.

    Attributes:
        axes: the axis controllers, padded to one order (:meth:`of`).
        masses: the nominal masses / inertias (rigid-body feedforward, analysis).
        fs: sampling frequency [Hz].
        description: where the controller came from (for reports and logs).
    """

    description: str = "discrete LTI controller per axis (napas_gpt.sim.lti_controller)"

    @classmethod
    def of(
        cls,
        axes: Sequence[LTIAxisController | AxisController],
        masses: Sequence[float],
        description: str | None = None,
    ) -> LTIStageController:
        """Six axes (design-family ones converted with :meth:`LTIAxisController.from_axis`),
        padded to their largest order; all must share one rate."""
        if len(axes) != len(AXIS_NAMES) or len(masses) != len(AXIS_NAMES):
            raise NapasError(
                f"LTIStageController: need {len(AXIS_NAMES)} axes and masses, "
                f"got {len(axes)} and {len(masses)}"
            )
        lti = [
            a if isinstance(a, LTIAxisController) else LTIAxisController.from_axis(a, m)
            for a, m in zip(axes, masses)
        ]
        rates = {a.fs for a in lti}
        if len(rates) != 1:
            raise NapasError(f"LTIStageController: axes run at different rates {sorted(rates)}")
        order = max(a.order for a in lti)
        kwargs = {} if description is None else {"description": description}
        return cls(
            axes=tuple(a.padded(order) for a in lti),
            masses=tuple(float(m) for m in masses),
            fs=float(rates.pop()),
            **kwargs,
        )

    @classmethod
    def from_meta(
        cls, meta: ControllerMeta, masses: Sequence[float], where: str
    ) -> LTIStageController:
        """The coefficients of ``meta`` (one of ``sos``, ``tf``, ``ss``) at ``meta.fs``,
        analysed with ``masses``; checked stable (:func:`check_lti_stable`)."""
        form = meta.coefficient_form
        if form is None:
            raise NapasError(f"{where}: meta.controller carries no coefficients (sos, tf or ss)")
        entries = getattr(meta, form)
        axes = []
        for entry, mass in zip(entries, masses):
            if form == "sos":
                axes.append(LTIAxisController.from_sos(entry, meta.fs, mass))
            elif form == "tf":
                axes.append(LTIAxisController.from_tf(entry[0], entry[1], meta.fs, mass))
            else:
                axes.append(LTIAxisController.from_ss(*entry, meta.fs, mass))
        stage = cls.of(axes, masses, description=f"meta.controller ({form})")
        check_lti_stable(stage, masses, f"{where}: meta.controller ({form})")
        return stage

    def controller_meta(self) -> ControllerMeta:
        """The coefficients as a log's ``meta.controller``: the axes' common form, else ``ss``."""
        forms = {a.form for a in self.axes}
        form = forms.pop() if len(forms) == 1 else "ss"
        if form == "ss":
            entries = tuple(
                tuple(tuple(tuple(float(v) for v in row) for row in m) for m in _unpadded(a))
                for a in self.axes
            )
        else:
            entries = tuple(a.meta_entry() for a in self.axes)
        bandwidths = tuple(a.bandwidth_hz for a in self.axes)
        known = all(math.isfinite(b) and b > 0 for b in bandwidths)
        return ControllerMeta(
            bandwidth_hz=bandwidths if known else None,
            fs=self.fs,
            masses=tuple(self.masses),
            type=self.description,
            **{form: entries},
        )


def _unpadded(axis: LTIAxisController) -> StateSpace:
    n = axis.order - axis.padding
    return axis.a[:n, :n], axis.b[:n], axis.c[:, :n], axis.d


def check_lti_stable(
    controller: StageController,
    masses: Sequence[float] | None = None,
    where: str = "check_lti_stable",
    *,
    pole_tol: float = CONTROLLER_POLE_TOL,
) -> None:
    """One-line NapasError if an axis' controller or its closed loop is unstable.

    The controller's poles may reach ``|z| = 1 + pole_tol`` (integrators); the closed loop
    with the ZOH plant of ``masses`` (default: the controller's) must have every pole
    strictly inside the unit circle. Works for any axes with ``state_space()``.
    """
    masses = tuple(controller.masses if masses is None else masses)
    for name, axis, mass in zip(AXIS_NAMES, controller.axes, masses):
        poles = axis.poles() if hasattr(axis, "poles") else np.roots(axis.den)
        if poles.size and np.max(np.abs(poles)) > 1.0 + pole_tol:
            raise NapasError(
                f"{where}: the controller of axis {name} is unstable "
                f"(pole |z| = {np.max(np.abs(poles)):.6g} > 1)"
            )
        loop = closed_loop_state_poles(axis, float(mass))
        radius = float(np.max(np.abs(loop)))
        if radius >= 1.0:
            raise NapasError(
                f"{where}: axis {name} gives an unstable closed loop with the nominal "
                f"mass {float(mass):g} (max |pole| {radius:.6g})"
            )
