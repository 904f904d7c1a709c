"""One time base for every signal of a log: checks, the sample rate, and interpolation.

A time vector must be finite and strictly increasing, and may not skip more than
``max_gap`` sample periods (the median step): either is an error naming the signal and the
index (0-based, and MATLAB's 1-based). Signals on another time vector (another dSPACE raster,
a decimated To Workspace block) are linearly interpolated onto the base, and a base that is
not uniformly sampled is replaced by a uniform one; both with a warning, never silently.
Clock time stamps (epoch, a target's uptime) are counted from the first one (:class:`Clock`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from napas_gpt.data.lab.units import to_si
from napas_gpt.errors import NapasError

__all__ = [
    "CLOCK_TIME_S",
    "Clock",
    "check_time",
    "interpolate",
    "is_uniform",
    "median_rate",
    "same_time",
    "uniform_base",
]


def check_time(t: np.ndarray, where: str, max_gap: float) -> None:
    """Raise a one-line :class:`NapasError` unless ``t`` is a usable time vector."""
    if t.ndim != 1 or len(t) < 2:
        raise NapasError(f"{where}: a time vector needs >= 2 samples, got shape {t.shape}")
    bad = np.nonzero(~np.isfinite(t))[0]
    if len(bad):
        i = int(bad[0])
        raise NapasError(f"{where}: time is {t[i]} at index {i} (MATLAB index {i + 1})")
    dt = np.diff(t)
    back = np.nonzero(dt <= 0)[0]
    if len(back):
        i = int(back[0])
        raise NapasError(
            f"{where}: time is not increasing at index {i + 1} (MATLAB index {i + 2}): "
            f"t = {t[i]:.9g} s then {t[i + 1]:.9g} s (non-monotonic time)"
        )
    step = float(np.median(dt))
    gaps = np.nonzero(dt > max_gap * step)[0]
    if len(gaps):
        i = int(gaps[0])
        raise NapasError(
            f"{where}: time jumps by {dt[i]:.6g} s ({dt[i] / step:.1f} sample periods) after "
            f"index {i} (MATLAB index {i + 1}), t = {t[i]:.9g} s; gaps over {max_gap:g} "
            f"samples are not interpolated (split the log, or raise max_gap_samples)"
        )


def median_rate(t: np.ndarray) -> float:
    """1 / the median step, to 9 significant digits (so 1/0.0005 is 2000, not 2000.0000000002)."""
    fs = 1.0 / float(np.median(np.diff(t)))
    return float(f"{fs:.9g}")


def is_uniform(t: np.ndarray, fs: float) -> bool:
    """Uniform at ``fs`` to the tolerance :class:`~napas_gpt.data.log.ClosedLoopLog` checks."""
    return bool(np.all(np.abs(np.diff(t) - 1.0 / fs) <= 1e-6 / fs + 1e-9))


def same_time(a: np.ndarray, b: np.ndarray, fs: float) -> bool:
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= 1e-6 / fs + 1e-12))


def uniform_base(t0: float, t1: float, fs: float) -> np.ndarray:
    """``t0 + k / fs`` for every k that stays within ``[t0, t1]`` (to 1e-6 of a sample)."""
    n = int(np.floor((t1 - t0) * fs + 1e-6)) + 1
    return t0 + np.arange(n) / fs


def interpolate(values: np.ndarray, t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of ``values`` (samples at ``t_from``) at ``t_to``
    (inside ``t_from``'s span). NaN samples (dropouts) stay NaN next to their neighbours."""
    out = np.empty((len(t_to), values.shape[1]))
    for j in range(values.shape[1]):
        out[:, j] = np.interp(t_to, t_from, values[:, j])
    return out


#: Time stamps beyond this [s] are clock times (epoch, a target's uptime): float64 steps
#: there are quantised (2.4e-7 s at 1.7e9 s), so they are counted from the first one.
CLOCK_TIME_S = 1e5


@dataclass
class Clock:
    """Raw time values -> s, every time vector of the file on one clock.

    Clock time stamps (above :data:`CLOCK_TIME_S`) are counted from the first converted
    vector's first sample, subtracted in the file's own unit before the scaling, so a
    0.5 ms step of an epoch-ms stamp stays 0.5 ms (a median step of 0.49996 ms would make
    the rate 2000.14 Hz); ``origin_s`` records it.
    """

    factor: float
    origin: float | None = None

    def seconds(self, raw: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw, dtype=np.float64)
        if self.origin is None:
            finite = raw[np.isfinite(raw)]
            first = float(finite[0]) if finite.size else 0.0
            self.origin = first if abs(first * self.factor) > CLOCK_TIME_S else 0.0
        return to_si(raw - self.origin if self.origin else raw, self.factor)

    @property
    def origin_s(self) -> float:
        return float(self.origin or 0.0) * self.factor
