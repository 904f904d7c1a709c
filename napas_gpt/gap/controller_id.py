r"""The feedback controller of a log without ``meta.controller``: checked, else identified.

The equivalent-force gap does not need the controller; re-simulating the error-domain gap
does. A log that does not say which controller it ran is read for it, per axis, from the
logged tracking error ``e = ref - q`` and feedback wrench ``f_fb``:

1. *The sim's design.* If ``C_design(z) e`` reproduces ``f_fb`` (VAF >=
   :data:`DESIGN_MATCH_VAF` on the held-out tail), the axis keeps the design controller
   (a simulated log without the meta is diagnosed exactly as before).
2. *Least-squares ARX.* Otherwise ``f_fb[k] = -sum_i a_i f_fb[k-i] + sum_j b_j e[k-j]``
   (``i = 1..n``, ``j = 0..n``) is fitted on the first :data:`FIT_FRACTION` of the log,
   for orders ``n = 1..``:data:`MAX_ORDER` (or the configured one). The equation holds
   exactly for a discrete LTI controller of order ``<= n`` whatever its state at the
   start (an integrator holding the gravity force included: a pole at ``z = 1``); columns
   are scaled to unit max before ``lstsq`` (QR with column pivoting). The order kept is
   the smallest whose controller is stable (poles ``|z| <= 1 +``
   :data:`IDENTIFIED_POLE_TOL`), closes a stable loop with the nominal mass, and whose
   held-out unexplained variance is within twice the best order's (or below 1e-4 %).
   Orders are tried upwards and the search stops at the first one below 1e-4 %.
   An axis the design reproduces better than the ARX (and well enough) keeps the design.

*Fit* (variance accounted for, VAF [%]): on the held-out tail (the last
``1 - FIT_FRACTION`` of the log), the controller is run free -- its state initialised from
the ``n`` logged samples before each valid stretch (``scipy.signal.lfiltic``), then fed
only the logged error -- and ``VAF = 100 (1 - sum (f_fb - f_hat)^2 / sum (f_fb -
mean)^2)``, clipped at 0; the denominator is at least ``N (1e-6 max|f_fb|)^2``
(:data:`VARIANCE_FLOOR`), so a held integrator force reproduced to that level counts as
100 %, not as an unexplained zero variance. It is a simulation fit, not a one-step
prediction (which an integrator makes trivially high).

An axis whose best fit stays below the configured minimum, or whose identified loop is
unstable, is a one-line NapasError naming the axis and the fit reached.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.data.signals import mask_to_runs
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import StageController
from napas_gpt.sim.lti_controller import (
    LTIAxisController,
    LTIStageController,
    closed_loop_state_poles,
)

__all__ = [
    "DESIGN_MATCH_VAF",
    "FIT_FRACTION",
    "IDENTIFIED_POLE_TOL",
    "MAX_ORDER",
    "AxisFit",
    "controller_fit",
    "fit_arx",
    "identify_controller",
    "tail_vaf",
]

#: The sim's design is kept on an axis whose held-out VAF reaches this [%].
DESIGN_MATCH_VAF = 99.99
#: Share of the log the ARX is fitted on; the rest (the tail) is held out for the fit.
FIT_FRACTION = 0.7
#: Highest ARX order tried when none is configured.
MAX_ORDER = 12
#: An identified controller pole may reach ``|z| = 1 + this`` (an integrator, estimated).
IDENTIFIED_POLE_TOL = 1e-3
#: Variations of f_fb below this share of its largest value count as constant (the VAF's
#: denominator is at least their energy): a held integrator force is reproduced, not 0 %.
VARIANCE_FLOOR = 1e-6
#: Fits this close to 100 % [%] are not improved on by a higher order.
_EXACT_UNEXPLAINED = 1e-4
_HINT = "put the controller in meta.controller (sos, tf or ss)"


@dataclass(frozen=True)
class AxisFit:
    """How one axis' controller was found and how well it reproduces the log.

    Attributes:
        axis: the axis name.
        source: ``'design'`` (the sim's design reproduces the log) or ``'identified'``.
        vaf_pct: held-out VAF of the controller kept [%].
        order: ARX order of an identified controller (None for the design).
        design_vaf_pct: held-out VAF of the sim's design [%].
    """

    axis: str
    source: str
    vaf_pct: float
    order: int | None
    design_vaf_pct: float

    def describe(self) -> str:
        if self.source == "design":
            return f"{self.axis}: sim design (fit {self.vaf_pct:.4g} %)"
        return (
            f"{self.axis}: ARX order {self.order} (fit {self.vaf_pct:.4g} %, "
            f"sim design {self.design_vaf_pct:.4g} %)"
        )


def single_threaded_blas() -> contextlib.AbstractContextManager[Any]:
    """One BLAS thread for the many small products of the fits and least-squares problems.

    OpenBLAS threads cost more to wake than a (12000 x 16) product takes on a loaded
    machine. threadpoolctl is optional.
    """
    try:
        from threadpoolctl import threadpool_limits  # optional dependency
    except ImportError:  # pragma: no cover - optional
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _valid(e: FloatArray, u: FloatArray) -> NDArray[np.bool_]:
    return np.isfinite(e) & np.isfinite(u)


def _tail_start(n: int) -> int:
    return int(math.floor(FIT_FRACTION * n))


def tail_vaf(
    num: FloatArray, den: FloatArray, e: FloatArray, u: FloatArray, start: int | None = None
) -> float:
    """Free-run VAF [%] of ``u = (num / den)(z^-1) e`` on ``[start, end)`` (module docstring).

    ``start`` defaults to the held-out tail; NaN samples split the stretch, each stretch
    starts from the logged history (its first ``n`` samples if none precedes it).
    """
    b, a = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    n = max(len(a), len(b)) - 1
    start = _tail_start(len(u)) if start is None else int(start)
    valid = _valid(e, u)
    residual, target = [], []
    for s, t in mask_to_runs(valid[start:]):
        s, t = s + start, t + start
        if s < n or not valid[s - n : s].all():
            s += n  # no logged history before the stretch: its head is the history
        if t - s < 1:
            continue
        past_u = u[s - n : s][::-1] if n else np.zeros(0)
        past_e = e[s - n : s][::-1] if n else np.zeros(0)
        zi = scipy.signal.lfiltic(b, a, past_u, past_e) if n else None
        if zi is None:
            y = scipy.signal.lfilter(b, a, e[s:t])
        else:
            y = scipy.signal.lfilter(b, a, e[s:t], zi=zi)[0]
        residual.append(u[s:t] - y)
        target.append(u[s:t])
    if not target:
        return 0.0
    res = np.concatenate(residual)
    tgt = np.concatenate(target)
    with np.errstate(over="ignore", invalid="ignore"):
        sse = float(np.sum(res**2))
    sst = float(np.sum((tgt - tgt.mean()) ** 2))
    scale = float(np.max(np.abs(tgt)))
    floor = tgt.size * (VARIANCE_FLOOR * scale) ** 2  # a constant f_fb is not 0 %
    denominator = max(sst, floor)
    if denominator <= 0.0:
        return 100.0 if sse == 0.0 else 0.0
    if not math.isfinite(sse):
        return 0.0
    return max(0.0, 100.0 * (1.0 - sse / denominator))


def fit_arx(
    e: FloatArray, u: FloatArray, order: int, stop: int | None = None
) -> tuple[FloatArray, FloatArray]:
    """Least-squares ARX ``(num, den)`` in ``z^-1`` of ``u`` on ``e``, rows ``k < stop``.

    ``den = [1, a_1..a_n]``, ``num = [b_0..b_n]``; rows whose ``n + 1`` samples are not all
    finite are left out.
    """
    n = int(order)
    stop = _tail_start(len(u)) if stop is None else int(stop)
    valid = _valid(e, u)
    k = np.arange(n, stop)
    ok = np.ones(k.size, dtype=bool)
    for lag in range(n + 1):
        ok &= valid[k - lag]
    k = k[ok]
    if k.size < 4 * (2 * n + 1):
        raise NapasError(f"fit_arx: only {k.size} complete rows for order {n}")
    e0 = np.where(valid, e, 0.0)
    u0 = np.where(valid, u, 0.0)
    columns = [-u0[k - i] for i in range(1, n + 1)] + [e0[k - j] for j in range(n + 1)]
    phi = np.column_stack(columns)
    scale = np.max(np.abs(phi), axis=0)
    scale[scale == 0.0] = 1.0
    theta = scipy.linalg.lstsq(phi / scale, u0[k], lapack_driver="gelsy")[0] / scale
    return theta[n:], np.concatenate([[1.0], theta[:n]])


def _stable(axis: LTIAxisController, mass: float) -> tuple[bool, float]:
    poles = axis.poles()
    if poles.size and np.max(np.abs(poles)) > 1.0 + IDENTIFIED_POLE_TOL:
        return False, float(np.max(np.abs(poles)))
    radius = float(np.max(np.abs(closed_loop_state_poles(axis, mass))))
    return radius < 1.0, radius


def _identify_axis(
    e: FloatArray,
    u: FloatArray,
    fs: float,
    mass: float,
    order: int | None,
) -> tuple[LTIAxisController | None, float, int | None, str]:
    """Best ARX axis controller, its fit and order (None if none is stable) and why not."""
    orders = [int(order)] if order is not None else list(range(1, MAX_ORDER + 1))
    found: list[tuple[int, float, LTIAxisController]] = []
    best_fit, best_unstable, reason = 0.0, -1.0, ""
    for n in orders:
        try:
            num, den = fit_arx(e, u, n)
        except NapasError:
            break  # too few samples for this order (and every higher one)
        if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
            continue
        fit = tail_vaf(num, den, e, u)
        best_fit = max(best_fit, fit)
        axis = LTIAxisController.from_tf(num, den, fs, mass)
        stable, radius = _stable(axis, mass)
        if not stable:
            if fit >= best_unstable:
                best_unstable = fit
                reason = f"ARX order {n} (fit {fit:.4g} %) has max |pole| {radius:.6g}"
            continue
        found.append((n, fit, axis))
        if 100.0 - fit <= _EXACT_UNEXPLAINED:
            break
    if not found:
        return None, best_fit, None, reason
    best = max(fit for _, fit, _ in found)
    limit = max(2.0 * (100.0 - best), _EXACT_UNEXPLAINED)
    n, fit, axis = next(item for item in found if 100.0 - item[1] <= limit)
    return axis, fit, n, ""


def identify_controller(
    log: ClosedLoopLog,
    design: StageController,
    masses: tuple[float, ...],
    *,
    order: int | None = None,
    min_vaf: float = 90.0,
    design_only: bool = False,
) -> tuple[StageController, list[AxisFit]]:
    """The controller of a log without ``meta.controller`` (module docstring) and its fits.

    ``design``: the sim's controller at the log's rate; returned itself if it reproduces
    every axis. ``design_only``: do not identify (an axis the design does not reproduce is
    an error). Raises a one-line NapasError naming the axis and the fit reached.
    """
    where = log.source
    if order is not None and (int(order) != order or int(order) < 1):
        raise NapasError(
            f"gap.sim.identify_order must be a positive integer or null, got {order!r}"
        )
    if not (0.0 <= float(min_vaf) <= 100.0):
        raise NapasError(f"gap.sim.identify_min_vaf must be in [0, 100] %, got {min_vaf!r}")
    error = log.ref - log.q
    fits: list[AxisFit] = []
    axes: list[Any] = []
    for i, name in enumerate(AXIS_NAMES):
        e, u = error[:, i], log.f_fb[:, i]
        design_axis = design.axes[i]
        design_fit = tail_vaf(design_axis.num, design_axis.den, e, u)
        if design_fit >= DESIGN_MATCH_VAF:
            fits.append(AxisFit(name, "design", design_fit, None, design_fit))
            axes.append(design_axis)
            continue
        if design_only:
            raise NapasError(
                f"{where}: log was made with another controller (no meta.controller, and the "
                f"sim's controller reproduces its error -> f_fb on axis {name} with fit "
                f"{design_fit:.4g} % < {DESIGN_MATCH_VAF} %); give meta.controller or "
                "gap.sim.controller_mismatch=use_log"
            )
        with single_threaded_blas():
            axis, fit, n, reason = _identify_axis(e, u, log.sample_rate, masses[i], order)
        if axis is None or fit < design_fit:
            if design_fit >= min_vaf:
                fits.append(AxisFit(name, "design", design_fit, None, design_fit))
                axes.append(design_axis)
                continue
        if fit < min_vaf:
            raise NapasError(
                f"{where}: cannot identify the feedback controller on axis {name} from "
                f"error -> f_fb (fit {fit:.1f} % < {float(min_vaf):g} %); {_HINT}"
            )
        if axis is None:
            raise NapasError(
                f"{where}: cannot identify the feedback controller on axis {name} from "
                f"error -> f_fb (the identified loop is unstable: {reason}); {_HINT}"
            )
        fits.append(AxisFit(name, "identified", fit, n, design_fit))
        axes.append(axis)
    if all(f.source == "design" for f in fits):
        return design, fits
    stage = LTIStageController.of(
        axes, masses, description="identified from the log's error -> f_fb (ARX, least squares)"
    )
    return stage, fits


def controller_fit(controller: StageController, log: ClosedLoopLog) -> dict[str, float]:
    """Held-out VAF [%] per axis of ``controller`` against the log's error -> f_fb."""
    error = log.ref - log.q
    return {
        name: tail_vaf(axis.num, axis.den, error[:, i], log.f_fb[:, i])
        for i, (name, axis) in enumerate(zip(AXIS_NAMES, controller.axes))
    }
