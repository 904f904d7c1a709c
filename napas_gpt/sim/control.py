"""Per-axis feedback design for the rigid-body-decoupled NAPAS stage.

(One module past 600 lines on purpose: the design rules and the loop analysis that checks
them -- S, T, PS, margins, stability -- are one controller family's, read together.)

After commutation and rigid-body decoupling the plant seen by the feedback controller
is treated as diagonal in the six physical axes x, y, z, rx, ry, rz, each a double
integrator

    P(s) = 1 / (m s^2)

with ``m`` the mass [kg] for x, y, z and the inertia [kg m^2] for rx, ry, rz.
NAPAS defaults (:data:`NAPAS_MASSES`): mass 9.4 kg, Jx = Jy = 0.07 kg m^2,
Jz = 0.14 kg m^2.

Controller (loop-shaping rules for a double integrator, crossover ``wc = 2 pi fc``)::

    C(s) = k * (s + wi) / s                       PI,       wi  = wc / integrator_ratio
             * (s / wz + 1) / (s / wp + 1)        lead,     wz  = wc / lead_ratio,
                                                            wp  = wc * lead_ratio
             * wlp^2 / (s^2 + 2 zeta wlp s + wlp^2)  low-pass, wlp = wc * lowpass_ratio

The lead's maximum phase ``asin((r^2 - 1) / (r^2 + 1))`` (r = lead_ratio) sits at
``sqrt(wz wp) = wc``; the gain ``k`` gives ``|C(j wc) P(j wc)| = 1`` for the continuous
loop. ``C`` is discretised with Tustin, ``s = 2 fs (z - 1) / (z + 1)``, without
prewarping. The plant used for analysis is the exact zero-order-hold discretisation

    P_d(z) = Ts^2 / (2 m) * (z^-1 + z^-2) / (1 - z^-1)^2.

Conventions: discrete polynomials are in ``z^-1`` with ``den[0] = 1`` (the
``scipy.signal.lfilter`` convention); continuous ones are in ``s``, highest power
first. The loop is ``e = r - y``, ``u = C e``, ``y = P (u + f_d)`` with ``f_d`` an
input force disturbance, so

    L = C P,   S = 1 / (1 + L),   T = L / (1 + L),   PS = P / (1 + L),
    y = T r + PS f_d,   e = S r - PS f_d.

Default rules: ``lowpass_ratio`` defaults to 8 (not 6): with 6 the default 9.5 Hz
design at 2 kHz has only ~27.5 deg phase margin and a 7 dB sensitivity peak; 8 gives
~31 deg and < 6 dB.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
import torch
from numpy.typing import ArrayLike, NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import (
    AXIS_NAMES,
    CONTROL_RATE_HZ,
    GRAVITY,
    NAPAS_MASSES,
    VALIDATION_BANDWIDTH_HZ,
)
from napas_gpt.data.controller_meta import ControllerMeta
from napas_gpt.errors import NapasError, positive_number

__all__ = [
    "AxisController",
    "LoopMargins",
    "LoopResponse",
    "StageController",
    "check_stable",
    "controller_meta",
    "closed_loop_poles",
    "complementary_sensitivity",
    "design_axis_controller",
    "design_controller",
    "evaluate_z",
    "frequency_grid",
    "loop_analysis",
    "loop_frequency_response",
    "observer_canonical",
    "process_sensitivity",
    "rigid_body_feedforward",
    "sensitivity",
    "zoh_double_integrator",
]

ComplexArray = NDArray[np.complex128]
#: A discrete SISO realisation ``(A, B, C, D)``: ``x[k+1] = A x + B e``, ``u = C x + D e``.
StateSpace = tuple[FloatArray, FloatArray, FloatArray, FloatArray]

_RULE_NAMES = ("integrator_ratio", "lead_ratio", "lowpass_ratio", "lowpass_damping")


def _evaluate_discrete(num: ArrayLike, den: ArrayLike, freq_hz: ArrayLike, fs: float) -> Any:
    """``H(e^{j 2 pi f / fs})`` of a transfer function in ``z^-1`` polynomials."""
    return evaluate_z(num, den, np.exp(-2j * np.pi * np.asarray(freq_hz, dtype=np.float64) / fs))


def evaluate_z(num: ArrayLike, den: ArrayLike, z_inv: Any) -> Any:
    """``num / den`` at the points ``z_inv`` (= ``z^-1``), polynomials in ``z^-1``."""
    # np.polyval wants highest power first; in z^-1 that is the last coefficient.
    return np.polyval(np.asarray(num)[::-1], z_inv) / np.polyval(np.asarray(den)[::-1], z_inv)


def zoh_double_integrator(mass: float, fs: float) -> tuple[FloatArray, FloatArray]:
    """ZOH discretisation of ``1 / (m s^2)`` at ``fs``: ``(num, den)`` in ``z^-1``.

    ``P_d(z) = Ts^2 / (2 m) (z^-1 + z^-2) / (1 - 2 z^-1 + z^-2)``, i.e. the exact
    recursion ``x[k+1] = x[k] + Ts v[k] + Ts^2 / (2 m) F[k]``, ``v[k+1] = v[k] + Ts / m F[k]``.
    """
    m = positive_number(mass, "mass", "zoh_double_integrator")
    ts = 1.0 / positive_number(fs, "fs", "zoh_double_integrator")
    gain = ts**2 / (2.0 * m)
    return np.array([0.0, gain, gain]), np.array([1.0, -2.0, 1.0])


@dataclass(frozen=True)
class AxisController:
    """One axis' PID + lead + 2nd-order low-pass controller (see module docstring).

    Attributes:
        mass: mass or inertia the gain was designed for [kg or kg m^2].
        bandwidth_hz: target crossover frequency fc [Hz].
        fs: sampling frequency [Hz].
        integrator_ratio, lead_ratio, lowpass_ratio, lowpass_damping: design rules.
        gain: ``k`` of the continuous controller [N/m or N m/rad].
        num_continuous, den_continuous: ``C(s)`` polynomials in ``s``, highest power first.
        num, den: Tustin-discretised ``C(z)`` polynomials in ``z^-1``, ``den[0] = 1``.
    """

    mass: float
    bandwidth_hz: float
    fs: float
    integrator_ratio: float
    lead_ratio: float
    lowpass_ratio: float
    lowpass_damping: float
    gain: float
    num_continuous: FloatArray
    den_continuous: FloatArray
    num: FloatArray
    den: FloatArray

    @property
    def ts(self) -> float:
        """Sampling time [s]."""
        return 1.0 / self.fs

    @property
    def order(self) -> int:
        """Number of states of the discrete controller."""
        return max(len(self.num), len(self.den)) - 1

    def frequency_response(self, freq_hz: ArrayLike) -> ComplexArray:
        """Discrete ``C(e^{j 2 pi f Ts})`` at ``freq_hz``."""
        return _evaluate_discrete(self.num, self.den, freq_hz, self.fs)

    def continuous_frequency_response(self, freq_hz: ArrayLike) -> ComplexArray:
        """Continuous ``C(j 2 pi f)`` at ``freq_hz``."""
        s = 2j * np.pi * np.asarray(freq_hz, dtype=np.float64)
        return np.polyval(self.num_continuous, s) / np.polyval(self.den_continuous, s)

    def state_space(self) -> StateSpace:
        """Discrete ``(A, B, C, D)`` whose state is the direct-form-II-transposed state.

        ``x[k+1] = A x[k] + B e[k]``, ``u[k] = C x[k] + D e[k]``; the state equals
        ``scipy.signal.lfilter``'s ``zi``. Observer canonical form with ``A[i, 0] = -a[i+1]``, ones on the
        superdiagonal, ``B[i] = b[i+1] - a[i+1] b[0]``, ``C = [1, 0, ...]``, ``D = b[0]``.
        """
        return observer_canonical(*_padded(self.num, self.den))


def observer_canonical(b: FloatArray, a: FloatArray) -> StateSpace:
    """Observer canonical (DF2T) ``(A, B, C, D)`` of ``b / a``, equal-length ``z^-1``
    polynomials with ``a[0] = 1`` (:meth:`AxisController.state_space`); a static gain
    (length 1) gives the empty realisation with ``D = b[0]``."""
    n = len(a) - 1
    a_matrix = np.zeros((n, n))
    c_matrix = np.zeros((1, n))
    if n:
        a_matrix[:, 0] = -a[1:]
        a_matrix[:-1, 1:] = np.eye(n - 1)
        c_matrix[0, 0] = 1.0
    b_matrix = (b[1:] - a[1:] * b[0]).reshape(n, 1)
    return a_matrix, b_matrix, c_matrix, np.array([[b[0]]])


def _padded(num: ArrayLike, den: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Equal-length ``z^-1`` numerator and denominator (zeros appended = no delay change)."""
    b = np.asarray(num, dtype=np.float64)
    a = np.asarray(den, dtype=np.float64)
    n = max(len(b), len(a))
    return np.pad(b, (0, n - len(b))), np.pad(a, (0, n - len(a)))


def design_axis_controller(
    mass: float,
    bandwidth_hz: float,
    fs: float,
    integrator_ratio: float = 5.0,
    lead_ratio: float = 3.0,
    lowpass_ratio: float = 8.0,
    lowpass_damping: float = 0.7,
    *,
    check_stability: bool = True,
) -> AxisController:
    """Design ``C`` for ``1 / (m s^2)`` with crossover ``bandwidth_hz`` (module docstring).

    ``k = m wc^2 / |PI(j wc) lead(j wc) lowpass(j wc) / k|`` so that
    ``|C(j wc) P(j wc)| = 1`` in continuous time; ``C`` is then discretised with
    Tustin at ``fs`` (no prewarp, so the discrete crossover is close to, not exactly at,
    ``bandwidth_hz``). A low-pass placed above Nyquist is not rejected: Tustin maps it
    below Nyquist, and the stability check judges the result.

    Raises:
        NapasError: non-positive / non-finite arguments, ``lead_ratio < 1``,
            ``bandwidth_hz >= fs / 2``, or (``check_stability``) a closed loop with the
            ZOH plant of ``mass`` that is unstable.
    """
    where = "design_axis_controller"
    m = positive_number(mass, "mass", where)
    fc = positive_number(bandwidth_hz, "bandwidth_hz", where)
    fs = positive_number(fs, "fs", where)
    ri = positive_number(integrator_ratio, "integrator_ratio", where)
    rl = positive_number(lead_ratio, "lead_ratio", where)
    rlp = positive_number(lowpass_ratio, "lowpass_ratio", where)
    zeta = positive_number(lowpass_damping, "lowpass_damping", where)
    if rl < 1.0:
        raise NapasError(f"{where}: lead_ratio must be >= 1 (pole above zero), got {rl:g}")
    if fc >= fs / 2.0:
        raise NapasError(
            f"{where}: bandwidth_hz {fc:g} Hz must be below the Nyquist frequency {fs / 2:g} Hz"
        )

    wc = 2.0 * math.pi * fc
    wi, wz, wp, wlp = wc / ri, wc / rl, wc * rl, wc * rlp
    # Continuous polynomials are highest power first, so np.polymul is the right product.
    num_shape = np.polymul([1.0, wi], [1.0 / wz, 1.0]) * wlp**2
    den = np.polymul(np.polymul([1.0, 0.0], [1.0 / wp, 1.0]), [1.0, 2.0 * zeta * wlp, wlp**2])
    shape_at_crossover = abs(np.polyval(num_shape, 1j * wc) / np.polyval(den, 1j * wc))
    # |P(j wc)| = 1 / (m wc^2), so this k makes |L(j wc)| = 1.
    gain = m * wc**2 / shape_at_crossover
    num = gain * num_shape
    num_d, den_d = scipy.signal.bilinear(num, den, fs=fs)
    controller = AxisController(
        mass=m,
        bandwidth_hz=fc,
        fs=fs,
        integrator_ratio=ri,
        lead_ratio=rl,
        lowpass_ratio=rlp,
        lowpass_damping=zeta,
        gain=float(gain),
        num_continuous=np.asarray(num, dtype=np.float64),
        den_continuous=np.asarray(den, dtype=np.float64),
        num=np.asarray(num_d, dtype=np.float64) / den_d[0],
        den=np.asarray(den_d, dtype=np.float64) / den_d[0],
    )
    if check_stability:
        check_stable(controller)
    return controller


@dataclass(frozen=True)
class StageController:
    """Six decoupled :class:`AxisController` s in :data:`AXIS_NAMES` order.

    Attributes:
        axes: the controllers, order x, y, z, rx, ry, rz.
        masses: masses / inertias each axis was designed for.
        fs: sampling frequency [Hz].
    """

    axes: tuple[AxisController, ...]
    masses: tuple[float, ...]
    fs: float

    names = AXIS_NAMES

    def __getitem__(self, key: int | str) -> AxisController:
        if isinstance(key, str):
            if key not in AXIS_NAMES:
                raise NapasError(f"StageController: unknown axis {key!r}, expected {AXIS_NAMES}")
            key = AXIS_NAMES.index(key)
        return self.axes[key]

    def __len__(self) -> int:
        return len(self.axes)

    def state_space(self) -> StateSpace:
        """Block-diagonal discrete ``(A, B, C, D)`` with 6 inputs (errors) and 6 outputs."""
        blocks = [axis.state_space() for axis in self.axes]
        return tuple(  # type: ignore[return-value]
            scipy.linalg.block_diag(*[block[i] for block in blocks]) for i in range(4)
        )

    def margins(self) -> dict[str, LoopMargins]:
        """:func:`loop_analysis` of every axis with its design mass, keyed by axis name."""
        return {
            name: loop_analysis(axis, mass)
            for name, axis, mass in zip(AXIS_NAMES, self.axes, self.masses)
        }


def design_controller(
    bandwidth_hz: float = VALIDATION_BANDWIDTH_HZ,
    fs: float = CONTROL_RATE_HZ,
    masses: Sequence[float] = NAPAS_MASSES,
    **rules: float,
) -> StageController:
    """Six axis controllers with the same bandwidth and rules (x, y, z, rx, ry, rz).

    The rigid-body-decoupled plant is treated as diagonal: axis ``i`` is ``1/(m_i s^2)``.
    ``rules`` are :func:`design_axis_controller`'s ``integrator_ratio``, ``lead_ratio``,
    ``lowpass_ratio``, ``lowpass_damping``. The default (9.5 Hz, 2 kHz) is the paper's
    low-bandwidth validation controller.

    Raises:
        NapasError: wrong number of masses, unknown rule, invalid design or an unstable
            axis (the message names the axis and its margins).
    """
    where = "design_controller"
    masses = tuple(float(m) for m in masses)
    if len(masses) != len(AXIS_NAMES):
        raise NapasError(
            f"{where}: masses must have {len(AXIS_NAMES)} entries {AXIS_NAMES}, got {len(masses)}"
        )
    unknown = sorted(set(rules) - set(_RULE_NAMES))
    if unknown:
        raise NapasError(f"{where}: unknown design rule(s) {unknown}, expected {_RULE_NAMES}")
    axes = []
    for name, mass in zip(AXIS_NAMES, masses):
        try:
            axes.append(
                design_axis_controller(mass, bandwidth_hz, fs, check_stability=False, **rules)
            )
        except NapasError as err:
            raise NapasError(f"{where}: axis {name!r}: {err}") from None
    stage = StageController(axes=tuple(axes), masses=masses, fs=float(fs))
    check_stable(stage)
    return stage


def closed_loop_poles(axis: AxisController, mass: float | None = None) -> ComplexArray:
    """Roots in ``z`` of the characteristic polynomial ``den_C den_P + num_C num_P``."""
    return np.roots(_characteristic_polynomial(axis, axis.mass if mass is None else mass))


def _multiply(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Product of two ``z^-1`` polynomials (keeps leading zeros, which are delays)."""
    return np.convolve(np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64))


def _add(p: FloatArray, q: FloatArray) -> FloatArray:
    """Sum of two ``z^-1`` polynomials, aligned at the ``z^0`` coefficient."""
    b, a = _padded(p, q)
    return b + a


def _characteristic_polynomial(axis: AxisController, mass: float) -> FloatArray:
    num_p, den_p = zoh_double_integrator(mass, axis.fs)
    char = _add(_multiply(axis.den, den_p), _multiply(axis.num, num_p))
    # In z^-1 the trailing coefficients may vanish (pure delay); trim them so the
    # z-polynomial has no spurious roots at 0. Leading coefficient is den_C[0] = 1.
    return np.trim_zeros(char, "b")


def _closed_loop(
    axis: AxisController, mass: float | None, numerator: Any
) -> tuple[FloatArray, FloatArray]:
    """``numerator(num_P, den_P) / char`` for the ZOH plant of ``mass`` (default: design)."""
    m = axis.mass if mass is None else mass
    num_p, den_p = zoh_double_integrator(m, axis.fs)
    return numerator(num_p, den_p), _characteristic_polynomial(axis, m)


def sensitivity(axis: AxisController, mass: float | None = None) -> tuple[FloatArray, FloatArray]:
    """Discrete ``S = 1 / (1 + C P_d) = den_C den_P / char`` as ``(num, den)`` in ``z^-1``."""
    return _closed_loop(axis, mass, lambda num_p, den_p: _multiply(axis.den, den_p))


def complementary_sensitivity(
    axis: AxisController, mass: float | None = None
) -> tuple[FloatArray, FloatArray]:
    """Discrete ``T = C P_d / (1 + C P_d)`` (reference to position) as ``(num, den)``."""
    return _closed_loop(axis, mass, lambda num_p, den_p: _multiply(axis.num, num_p))


def process_sensitivity(
    axis: AxisController, mass: float | None = None
) -> tuple[FloatArray, FloatArray]:
    """Discrete ``PS = P_d / (1 + C P_d) = num_P den_C / char`` as ``(num, den)`` in ``z^-1``.

    Maps an input force disturbance ``f_d`` (added to the controller force) to the
    position ``y = PS f_d``; the position error ``e = r - y`` is ``-PS f_d``.
    ``mass`` defaults to the design mass.
    """
    return _closed_loop(axis, mass, lambda num_p, den_p: _multiply(num_p, axis.den))


def frequency_grid(
    axis: AxisController, n_freq: int = 4000, f_min_hz: float | None = None
) -> FloatArray:
    """Log-spaced analysis grid [Hz] from ``f_min_hz`` (default fc / 1000) up to Nyquist.

    Nyquist itself is excluded (``P_d`` has its zero at ``z = -1``, where the phase is
    undefined). Returns ``n_freq`` frequencies.
    """
    if int(n_freq) < 10:
        raise NapasError(f"frequency_grid: n_freq must be >= 10, got {n_freq!r}")
    nyquist = axis.fs / 2.0
    f_min = axis.bandwidth_hz / 1000.0 if f_min_hz is None else float(f_min_hz)
    if not (0.0 < f_min < nyquist):
        raise NapasError(f"frequency_grid: f_min_hz must be in (0, {nyquist:g}) Hz, got {f_min}")
    return np.logspace(math.log10(f_min), math.log10(nyquist), int(n_freq), endpoint=False)


@dataclass(frozen=True)
class LoopResponse:
    """Frequency responses on ``freq_hz`` [Hz] of one discrete loop (complex arrays).

    ``controller`` C, ``plant`` P_d (ZOH), ``open_loop`` L = C P_d, ``sensitivity``
    S = 1/(1+L), ``complementary_sensitivity`` T = L/(1+L), ``process_sensitivity``
    PS = P_d/(1+L) (force disturbance -> position).
    """

    freq_hz: FloatArray
    controller: ComplexArray
    plant: ComplexArray
    open_loop: ComplexArray
    sensitivity: ComplexArray
    complementary_sensitivity: ComplexArray
    process_sensitivity: ComplexArray


def loop_frequency_response(
    axis: AxisController, mass: float | None = None, freq_hz: ArrayLike | None = None
) -> LoopResponse:
    """Evaluate C, P_d, L, S, T and PS at ``freq_hz`` (default :func:`frequency_grid`)."""
    m = axis.mass if mass is None else positive_number(mass, "mass", "loop_frequency_response")
    f = frequency_grid(axis) if freq_hz is None else np.asarray(freq_hz, dtype=np.float64)
    controller = axis.frequency_response(f)
    plant = _evaluate_discrete(*zoh_double_integrator(m, axis.fs), f, axis.fs)
    open_loop = controller * plant
    return LoopResponse(
        freq_hz=f,
        controller=controller,
        plant=plant,
        open_loop=open_loop,
        sensitivity=1.0 / (1.0 + open_loop),
        complementary_sensitivity=open_loop / (1.0 + open_loop),
        process_sensitivity=plant / (1.0 + open_loop),
    )


@dataclass(frozen=True)
class LoopMargins:
    """Margins of the discrete loop ``L(e^{j w Ts}) = C(z) P_d(z)``.

    Attributes:
        bandwidth_hz: first 0 dB crossing of |L| [Hz] (nan if none).
        crossover_frequencies_hz: all 0 dB crossings [Hz].
        phase_margin_deg: ``mod(angle L, 360) - 180`` at the crossing with the smallest
            absolute value [deg] (inf if no crossing).
        gain_margin_db: ``-20 log10 |L|`` at the -180 deg crossing with ``|L| < 1`` that
            allows the least gain increase [dB] (inf if none).
        gain_margin_frequency_hz: its frequency [Hz] (nan if none).
        lower_gain_margin_db: the same for -180 deg crossings with ``|L| > 1`` (the gain
            reduction a conditionally stable loop tolerates; negative dB, -inf if none).
        modulus_margin: ``min |1 + L|`` (distance of the Nyquist curve to -1).
        modulus_margin_frequency_hz: its frequency [Hz].
        peak_sensitivity_db: ``-20 log10(modulus_margin) = max |S|`` [dB].
        stable: all closed-loop poles strictly inside the unit circle.
        spectral_radius: ``max |pole|`` of the closed loop.
    """

    bandwidth_hz: float
    crossover_frequencies_hz: tuple[float, ...]
    phase_margin_deg: float
    gain_margin_db: float
    gain_margin_frequency_hz: float
    lower_gain_margin_db: float
    modulus_margin: float
    modulus_margin_frequency_hz: float
    peak_sensitivity_db: float
    stable: bool
    spectral_radius: float

    def summary(self) -> str:
        """One-line human-readable summary."""
        return (
            f"bandwidth {self.bandwidth_hz:.4g} Hz, phase margin {self.phase_margin_deg:.3g} deg, "
            f"gain margin {self.gain_margin_db:.3g} dB, modulus margin {self.modulus_margin:.3g} "
            f"(peak |S| {self.peak_sensitivity_db:.3g} dB), "
            f"{'stable' if self.stable else 'UNSTABLE'} (max |pole| {self.spectral_radius:.6g})"
        )


def _phase_margin(
    open_loop: Callable[[Any], Any], grid: FloatArray, response: ComplexArray
) -> tuple[list[float], float, float]:
    """The 0 dB crossings of ``|L|`` [Hz] (bracketed on ``grid``, where L is ``response``,
    refined by ``brentq``), the phase margin [deg] and the bandwidth [Hz] (:class:`LoopMargins`)."""
    brackets = np.nonzero(np.diff(np.sign(np.abs(response) - 1.0)))[0]
    crossovers = [
        scipy.optimize.brentq(lambda f: float(abs(open_loop(f)) - 1.0), grid[i], grid[i + 1])
        for i in brackets
    ]
    if not crossovers:
        return crossovers, math.inf, math.nan
    pm = np.remainder(np.angle(open_loop(np.array(crossovers)), deg=True), 360.0) - 180.0
    return crossovers, float(pm[np.argmin(np.abs(pm))]), float(crossovers[0])


def _gain_margins(
    open_loop: Callable[[Any], Any], grid: FloatArray, response: ComplexArray
) -> tuple[float, float, float]:
    """Gain margin [dB], its frequency [Hz] and the lower gain margin [dB]
    (:class:`LoopMargins`) from the -180 deg crossings of L, refined by ``brentq``."""
    # -180 deg crossings: angle(-L) changes sign where L is on the negative real axis;
    # the Re(L) <= 0 filter drops the +-180 deg wrap of angle(-L) at the positive axis.
    angle_brackets = np.nonzero(np.diff(np.sign(np.angle(-response))))[0]
    angle_brackets = angle_brackets[np.real(response[angle_brackets]) <= 0.0]
    upper, lower = [], []
    for i in angle_brackets:
        f180 = scipy.optimize.brentq(lambda f: float(np.angle(-open_loop(f))), grid[i], grid[i + 1])
        value = open_loop(f180)
        if np.real(value) > 0.0:
            continue
        gain_margin = -20.0 * math.log10(abs(value)) if abs(value) > 0 else math.inf
        (upper if abs(value) < 1.0 else lower).append((gain_margin, f180))
    gm_db, gm_f = min(upper) if upper else (math.inf, math.nan)
    return float(gm_db), float(gm_f), float(max(lower)[0] if lower else -math.inf)


def _modulus_margin(
    open_loop: Callable[[Any], Any], grid: FloatArray, response: ComplexArray
) -> tuple[float, float]:
    """``min |1 + L|`` and its frequency [Hz]: the grid minimum, refined by a bounded
    scalar minimisation around each local minimum on ``grid``."""
    distance = np.abs(1.0 + response)
    candidates = (
        np.nonzero((distance[1:-1] <= distance[:-2]) & (distance[1:-1] <= distance[2:]))[0] + 1
    )
    best_distance, best_f = float(distance.min()), float(grid[np.argmin(distance)])
    for i in candidates:
        result = scipy.optimize.minimize_scalar(
            lambda f: float(abs(1.0 + open_loop(f))),
            bounds=(grid[i - 1], grid[i + 1]),
            method="bounded",
            options={"xatol": grid[i] * 1e-10},
        )
        if result.fun < best_distance:
            best_distance, best_f = float(result.fun), float(result.x)
    return best_distance, best_f


def loop_analysis(
    axis: AxisController,
    mass: float | None = None,
    n_freq: int = 4000,
    f_min_hz: float | None = None,
) -> LoopMargins:
    """Bandwidth, phase / gain / modulus margins and stability of ``C P_d``.

    Crossings are bracketed on :func:`frequency_grid` and refined by root finding
    (``brentq``) on the exact discrete response; the modulus margin is refined with a
    bounded scalar minimisation around each grid minimum of ``|1 + L|``. Stability is
    decided by the closed-loop poles, not by the margins. ``mass`` defaults to the
    design mass.
    """
    m = axis.mass if mass is None else positive_number(mass, "mass", "loop_analysis")
    num_p, den_p = zoh_double_integrator(m, axis.fs)

    def open_loop(f: Any) -> Any:
        return axis.frequency_response(f) * _evaluate_discrete(num_p, den_p, f, axis.fs)

    grid = frequency_grid(axis, n_freq, f_min_hz)
    response = open_loop(grid)
    crossovers, phase_margin, bandwidth = _phase_margin(open_loop, grid, response)
    gm_db, gm_f, lower_gm_db = _gain_margins(open_loop, grid, response)
    modulus, modulus_f = _modulus_margin(open_loop, grid, response)
    poles = closed_loop_poles(axis, m)
    radius = float(np.max(np.abs(poles))) if poles.size else 0.0
    return LoopMargins(
        bandwidth_hz=bandwidth,
        crossover_frequencies_hz=tuple(float(f) for f in crossovers),
        phase_margin_deg=phase_margin,
        gain_margin_db=gm_db,
        gain_margin_frequency_hz=gm_f,
        lower_gain_margin_db=lower_gm_db,
        modulus_margin=modulus,
        modulus_margin_frequency_hz=modulus_f,
        peak_sensitivity_db=-20.0 * math.log10(modulus) if modulus > 0 else math.inf,
        stable=radius < 1.0,
        spectral_radius=radius,
    )


def check_stable(
    controller: AxisController | StageController,
    masses: float | Sequence[float] | None = None,
) -> None:
    """Raise :class:`NapasError` (with margins) if any axis' closed loop is unstable.

    ``masses`` is the plant mass (axis) or the six masses (stage); None uses the design
    masses, so a controller can also be checked against a mismatched plant.
    """
    if isinstance(controller, StageController):
        stage_masses = controller.masses if masses is None else tuple(masses)  # type: ignore[arg-type]
        if len(stage_masses) != len(controller.axes):
            raise NapasError(
                f"check_stable: need {len(controller.axes)} masses, got {len(stage_masses)}"
            )
        items = [
            (f"axis {name!r}", axis, m)
            for name, axis, m in zip(AXIS_NAMES, controller.axes, stage_masses)
        ]
    else:
        mass = controller.mass if masses is None else float(masses)  # type: ignore[arg-type]
        items = [("axis", controller, mass)]
    for name, axis, mass in items:
        poles = closed_loop_poles(axis, mass)
        if poles.size and np.max(np.abs(poles)) >= 1.0:
            margins = loop_analysis(axis, mass)
            raise NapasError(
                f"check_stable: {name} (mass {mass:g}, bandwidth {axis.bandwidth_hz:g} Hz, "
                f"fs {axis.fs:g} Hz) closed loop is unstable: {margins.summary()}"
            )


def rigid_body_feedforward(
    acc: Any, masses: Sequence[float] = NAPAS_MASSES, gravity: float = GRAVITY
) -> Any:
    """Rigid-body feedforward forces/torques ``m_i a_i``, plus ``m_z g`` on z (index 2).

    ``acc`` (T x 6) or (6,) accelerations [m/s^2, rad/s^2] in :data:`AXIS_NAMES` order
    (numpy or torch); returns the same shape/type [N, N m]. z points up, so hovering
    needs ``+m g``.
    """
    masses_array = np.asarray(masses, dtype=np.float64)
    if masses_array.shape != (len(AXIS_NAMES),):
        raise NapasError(
            f"rigid_body_feedforward: masses must have {len(AXIS_NAMES)} entries, "
            f"got shape {masses_array.shape}"
        )
    shape = tuple(acc.shape) if hasattr(acc, "shape") else np.shape(acc)
    if len(shape) not in (1, 2) or shape[-1] != len(AXIS_NAMES):
        raise NapasError(f"rigid_body_feedforward: acc must be (T x 6) or (6,), got {shape}")
    offset = np.zeros(len(AXIS_NAMES))
    offset[2] = masses_array[2] * float(gravity)
    if type(acc).__module__.startswith("torch"):
        m_t = torch.as_tensor(masses_array, dtype=acc.dtype, device=acc.device)
        return acc * m_t + torch.as_tensor(offset, dtype=acc.dtype, device=acc.device)
    return np.asarray(acc, dtype=np.float64) * masses_array + offset


def controller_meta(controller: StageController) -> ControllerMeta:
    """The design settings of ``controller``, as logs store them (``meta.controller``).

    A controller outside the design family (:class:`~napas_gpt.sim.lti_controller.LTIStageController`)
    writes its own (its coefficients).
    """
    own = getattr(controller, "controller_meta", None)
    if callable(own):
        return own()  # type: ignore[no-any-return]
    axis = controller.axes[0]
    return ControllerMeta(
        bandwidth_hz=tuple(a.bandwidth_hz for a in controller.axes),
        fs=controller.fs,
        masses=tuple(controller.masses),
        integrator_ratio=axis.integrator_ratio,
        lead_ratio=axis.lead_ratio,
        lowpass_ratio=axis.lowpass_ratio,
        lowpass_damping=axis.lowpass_damping,
        type="PID + lead + 2nd-order low-pass per axis (napas_gpt.sim.control)",
    )
