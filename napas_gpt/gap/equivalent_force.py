r"""The gap itself: real minus sim as a tracking error and as an equivalent force.

Real minus sim, as a tracking error :math:`\Delta e = e_\mathrm{real} - e_\mathrm{sim}` and as
an *equivalent disturbance force*: the input force that, added to the sim, reproduces the
gap, :math:`f_\mathrm{eq} = PS^{-1}(-\Delta e)`. Because :math:`PS^{-1} = P^{-1} + C`, it is
computed stably from the plant/controller relation

.. math::
    A f_\mathrm{eq} = m\, D_2 \Delta q - A\, (\Delta f_{fb} + \Delta f_{ff}),\qquad
    D_2 = \frac{(1 - z^{-1})^2}{T_s^2},\quad A = z^{-1}\frac{1 + z^{-1}}{2}

(:math:`\Delta q = q_\mathrm{real} - q_\mathrm{sim}`). This is exact for the ZOH plant:
:math:`y_k - 2 y_{k-1} + y_{k-2} = \frac{T_s^2}{2m}(F_{k-1} + F_{k-2})`. The non-causal,
marginally stable :math:`P^{-1}` is never formed: :math:`C(\Delta q)` is taken as the logged
feedback-force gap, which also stays right when the real controller started with a
wound-up integrator (a log cut from a running machine). The result is the equivalent force
seen through the ZOH average :math:`A` (1.5 samples late, zero at Nyquist); the attribution
passes every candidate through the same :math:`A`, so the fit is exact. A measurement term
:math:`s` shows up as :math:`m D_2 s` (:func:`measurement_to_force`): with :math:`q = y + s`
the loop is driven by :math:`-s` through the controller, and in the true position the
error appears through the complementary sensitivity, :math:`\Delta y = -T s`.

This is not a simulator: it compares a log with a re-simulation of it
(:mod:`napas_gpt.gap.sim_model`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.data.log import LOG_CHANNELS, ClosedLoopLog, nan_segments
from napas_gpt.errors import NapasError
from napas_gpt.gap.sim_model import SimTrace
from napas_gpt.gap.terms import ENTRY_POINTS

__all__ = [
    "Gap",
    "compute_gap",
    "force_to_gap_domain",
    "mass_second_difference",
    "measurement_to_force",
    "to_gap_domain",
    "zoh_average",
]


def to_gap_domain(x: FloatArray, enters: str, mass: Any, ts: float) -> FloatArray:
    """A term ``x`` (T, ...) in the equivalent-force domain: ``A x`` (force) or ``m D2 x``
    (measurement), along axis 0; ``mass`` broadcasts against ``x[k]``; NaN for k < 2."""
    x = np.asarray(x, dtype=np.float64)
    out = np.full_like(x, np.nan)
    if enters == "force":
        out[2:] = 0.5 * (x[1:-1] + x[:-2])
    elif enters == "measurement":
        out[2:] = mass * (x[2:] - 2.0 * x[1:-1] + x[:-2]) / ts**2
    else:
        raise NapasError(f"candidate term enters {enters!r}; expected one of {ENTRY_POINTS}")
    return out


def zoh_average(x: FloatArray) -> FloatArray:
    """``A x``: ``(x[k-1] + x[k-2]) / 2`` along axis 0 (NaN for k < 2)."""
    return to_gap_domain(x, "force", 1.0, 1.0)


def _axis_masses(masses: Sequence[float], ndim: int) -> FloatArray:
    """Masses (6,) shaped to broadcast over a (6, p, ...) row of basis columns."""
    return np.asarray(masses, dtype=np.float64).reshape((6,) + (1,) * (ndim - 2))


def mass_second_difference(x: FloatArray, masses: Sequence[float], ts: float) -> FloatArray:
    """``m D2 x``: ``m (x[k] - 2 x[k-1] + x[k-2]) / Ts^2`` along axis 0, axis 1 = the 6 axes.

    Extra trailing dimensions (candidate basis columns) broadcast.
    """
    x = np.asarray(x, dtype=np.float64)
    return to_gap_domain(x, "measurement", _axis_masses(masses, x.ndim), ts)


def measurement_to_force(s: FloatArray, masses: Sequence[float], ts: float) -> FloatArray:
    """Equivalent force of a measurement error ``s`` in the log's gap: ``m D2 s``.

    With ``q = y + s`` the loop is driven by ``-s`` through the controller; in the
    equivalent-force relation ``m D2 q - A f_cmd = A d + m D2 s`` it appears as ``m D2 s``.
    """
    return mass_second_difference(s, masses, ts)


def force_to_gap_domain(
    term: FloatArray, enters: str, masses: Sequence[float], ts: float
) -> FloatArray:
    """Map a candidate term (T x 6, force or measurement error) to the equivalent-force domain."""
    term = np.asarray(term, dtype=np.float64)
    return to_gap_domain(term, enters, _axis_masses(masses, term.ndim), ts)


@dataclass
class Gap:
    """Real minus sim for one log.

    Attributes:
        error: tracking-error gap e_real - e_sim (T x 6) [m, rad].
        force: equivalent disturbance force A f_eq (T x 6) [N, N m] (module docstring).
        valid: samples where every real channel (and the D2 / A stencil) is finite (T,).
        nan_segments: the log's NaN segments [start, stop).
    """

    error: FloatArray
    force: FloatArray
    valid: NDArray[np.bool_]
    nan_segments: list[tuple[int, int]]


def compute_gap(log: ClosedLoopLog, trace: SimTrace, masses: Sequence[float]) -> Gap:
    """Error gap and equivalent force of ``log`` against a re-simulation ``trace``.

    ``trace`` has ``q`` (measured pose), ``f_fb`` and ``f_ff`` (T x 6), e.g. a
    :class:`napas_gpt.gap.sim_model.SimTrace`.
    """
    ts = 1.0 / log.sample_rate
    dq = log.q - trace.q
    df = (log.f_fb + log.f_ff) - (trace.f_fb + trace.f_ff)
    force = mass_second_difference(dq, masses, ts) - zoh_average(df)
    finite = np.ones(len(log), dtype=bool)
    for name in LOG_CHANNELS[1:]:
        finite &= np.isfinite(getattr(log, name)).all(axis=1)
    valid = finite.copy()
    valid[1:] &= finite[:-1]
    valid[2:] &= finite[:-2]
    valid[:2] = False
    error = -dq
    return Gap(
        error=np.where(finite[:, None], error, np.nan),
        force=np.where(valid[:, None], force, np.nan),
        valid=valid,
        nan_segments=nan_segments(log),
    )
