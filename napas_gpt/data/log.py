"""Closed-loop log format: what the machine's real-time target (or the twin) records.

A log is a ``.npz`` file, or a MATLAB ``.mat`` file with the same variable names:

=========  ======  ==========================================================================
name       shape   meaning
=========  ======  ==========================================================================
``t``      T       time (s), uniformly sampled at ``meta.sample_rate``
``ref``    T x 6   translator reference pose in the metrology frame x, y, z, rx, ry, rz (m, rad)
``q``      T x 6   measured translator pose, same order (m, rad)
``q_cm``   T x 6   estimated coil/metrology pose x, y, z, chi, psi, zeta = w[2:8] (m, rad)
``f_fb``   T x 6   feedback wrench Fx, Fy, Fz, Tx, Ty, Tz (N, N m)
``f_ff``   T x 6   feedforward wrench, same order (N, N m), gravity compensation included
``meta``   str     JSON: ``sample_rate`` (Hz), ``units``, ``controller`` (its config),
                   ``feedforward`` (its config), ``source``; twin-made logs also carry
                   ``twin_ground_truth`` (the diagnosis never reads it)
=========  ======  ==========================================================================

The tracking error is ``ref - q``. NaN samples are allowed (dropouts) and reported by
:func:`nan_segments` (but not a channel that is NaN throughout, nor Inf anywhere);
nothing is silently interpolated.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.data.dataset import (
    MAX_PLAUSIBLE_POSE,
    MAX_PLAUSIBLE_POSITION_M,
    read_named,
    write_arrays,
)
from napas_gpt.data.signals import mask_to_runs
from napas_gpt.errors import NapasError, positive_number

LOG_CHANNELS = ("t", "ref", "q", "q_cm", "f_fb", "f_ff")
AXES = ("x", "y", "z", "rx", "ry", "rz")


@dataclass
class ClosedLoopLog:
    t: np.ndarray
    ref: np.ndarray
    q: np.ndarray
    q_cm: np.ndarray
    f_fb: np.ndarray
    f_ff: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    source: str = "<memory>"

    def __post_init__(self) -> None:
        validate_log(self)

    @property
    def sample_rate(self) -> float:
        return float(self.meta["sample_rate"])

    @property
    def error(self) -> np.ndarray:
        """Tracking error ref - q (T x 6)."""
        return self.ref - self.q

    def __len__(self) -> int:
        return len(self.t)

    def window(self, t_start: float, t_stop: float) -> ClosedLoopLog:
        """The samples with ``t_start <= t < t_stop`` [s] as a log of their own (times kept:
        a window of a long log, e.g. the first moves of a duty cycle with long dwells)."""
        keep = (self.t >= float(t_start)) & (self.t < float(t_stop))
        if int(keep.sum()) < 2:
            raise NapasError(
                f"{self.source}: the window [{t_start}, {t_stop}) s holds fewer than 2 samples"
                f" (the log spans {self.t[0]:g}..{self.t[-1]:g} s)"
            )
        return ClosedLoopLog(
            *(getattr(self, name)[keep] for name in LOG_CHANNELS),
            meta=dict(self.meta),
            source=f"{self.source}[{t_start:g}..{t_stop:g} s]",
        )


def validate_log(log: ClosedLoopLog) -> None:
    where = log.source
    for name in LOG_CHANNELS:
        setattr(log, name, np.asarray(getattr(log, name), dtype=np.float64))
    if log.t.ndim != 1 or len(log.t) < 2:
        raise NapasError(f"{where}: 't' must be a vector of >= 2 samples, got shape {log.t.shape}")
    n = len(log.t)
    for name in LOG_CHANNELS[1:]:
        a = getattr(log, name)
        if a.ndim != 2 or a.shape[1] != 6:
            raise NapasError(f"{where}: '{name}' must have shape (T, 6), got {a.shape}")
        if a.shape[0] != n:
            raise NapasError(
                f"{where}: '{name}' has {a.shape[0]} samples but 't' has {n} (mismatched lengths)"
            )
    if not np.all(np.isfinite(log.t)):
        raise NapasError(f"{where}: 't' has non-finite values")
    for name in LOG_CHANNELS[1:]:
        a = getattr(log, name)
        inf = np.isinf(a)
        if inf.any():
            row, col = (int(i) for i in np.argwhere(inf)[0])
            raise NapasError(
                f"{where}: '{name}' has {int(inf.sum())} infinite value(s), the first at "
                f"sample {row} column {col + 1} (NaN marks a dropout; Inf is no measurement)"
            )
        dead = np.flatnonzero(np.isnan(a).all(axis=0))
        if len(dead):
            raise NapasError(
                f"{where}: '{name}' column(s) {[int(c) + 1 for c in dead]} are NaN in every "
                "sample (an unmapped or dead channel, not a dropout)"
            )
    _check_scales(log, where)
    if "sample_rate" not in log.meta:
        raise NapasError(f"{where}: meta has no 'sample_rate' (Hz)")
    fs = positive_number(log.meta["sample_rate"], "meta.sample_rate [Hz]", where)
    dt = np.diff(log.t)
    if np.any(np.abs(dt - 1.0 / fs) > 1e-6 / fs + 1e-9):
        raise NapasError(f"{where}: 't' is not uniformly sampled at meta.sample_rate={fs:g} Hz")


def _check_scales(log: ClosedLoopLog, where: str) -> None:
    """Positions beyond a stage's stroke or a pose beyond air-mount scale are a unit error
    (mm or um read as m), stopped here rather than simulated as metres of travel."""
    for name in ("ref", "q"):
        xyz = np.abs(getattr(log, name)[:, :3])
        top = float(np.nanmax(xyz)) if np.isfinite(xyz).any() else 0.0
        if top > MAX_PLAUSIBLE_POSITION_M:
            raise NapasError(
                f"{where}: '{name}' x, y, z reach {top:g}; positions must be in metres (this "
                "looks like mm or um: check the unit)"
            )
    pose = np.abs(log.q_cm)
    top = float(np.nanmax(pose)) if np.isfinite(pose).any() else 0.0
    if top > MAX_PLAUSIBLE_POSE:
        col = int(np.nanargmax(np.nanmax(pose, axis=0))) + 1
        raise NapasError(
            f"{where}: 'q_cm' column {col} (coil/metrology pose) reaches {top:g}; the pose must "
            "be in m / rad at air-mount scale (um, urad): check units and column order"
        )


def nan_segments(log: ClosedLoopLog) -> list[tuple[int, int]]:
    """Half-open sample ranges [start, stop) where any channel is NaN."""
    bad = np.zeros(len(log.t), dtype=bool)
    for name in LOG_CHANNELS[1:]:
        bad |= ~np.isfinite(getattr(log, name)).all(axis=1)
    return mask_to_runs(bad)


def load_log(path: str | Path) -> ClosedLoopLog:
    """Load a canonical log (a lab's own file goes through a mapping:
    :func:`napas_gpt.data.lab.load_log`)."""
    arrays, meta = read_named(path, LOG_CHANNELS, "channel", "a log needs")
    return ClosedLoopLog(
        t=np.asarray(arrays["t"]).reshape(-1),
        ref=arrays["ref"],
        q=arrays["q"],
        q_cm=arrays["q_cm"],
        f_fb=arrays["f_fb"],
        f_ff=arrays["f_ff"],
        meta=meta,
        source=str(path),
    )


def save_log(log: ClosedLoopLog, path: str | Path) -> Path:
    """Write a log atomically as ``.npz`` or ``.mat`` (by suffix)."""
    arrays: dict[str, Any] = {k: getattr(log, k) for k in LOG_CHANNELS}
    arrays["meta"] = json.dumps(log.meta)
    return write_arrays(path, arrays)
