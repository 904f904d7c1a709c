r"""Where the gap lies: by axis, trajectory phase, frequency band, space and regressor.

All statistics use valid samples only (NaN segments and their stencil excluded); nothing
is interpolated. The equivalent force is shown in a *display band* (zero-phase
Butterworth low-pass, default 100 Hz, per valid segment): above it the equivalent force
of a log is dominated by position-sensor noise amplified by ``m s^2``.

Phases (derived from the log's reference alone)
    ``standstill``: all reference velocities and accelerations zero (relative tolerance);
    ``settling``: the first ``settling_time`` seconds of a standstill after motion;
    ``constant_velocity``: moving with zero acceleration; ``accelerating``: the rest of
    the motion (acceleration, deceleration, jerk phases).

Bands
    mean-square of the equivalent force per frequency band by Parseval on each valid
    segment (rectangular window: the band powers add up exactly to the total), next to
    the noise model's share of each band, so that the excess is the real gap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.optimize
import scipy.signal
from numpy.typing import NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.geometry import translator_in_coil_frame
from napas_gpt.data.signals import runs_to_mask
from napas_gpt.gap.config import LocalizeSection, section
from napas_gpt.gap.noise import NoiseModel
from napas_gpt.gap.signals import Signals

__all__ = [
    "PHASE_NAMES",
    "by_axis",
    "by_band",
    "by_phase",
    "by_space",
    "coherence",
    "derive_phases",
    "display_band",
    "estimate_pitch",
    "localization",
]

#: Phase label -> name (-1: invalid sample).
PHASE_NAMES = {0: "standstill", 1: "accelerating", 2: "constant_velocity", 3: "settling"}


def derive_phases(
    signals: Signals, settling_time: float = 0.25, rel_tol: float = 1e-6
) -> NDArray[np.int8]:
    """Phase label per sample from the reference (module docstring).

    ``rel_tol`` scales the largest reference velocity / acceleration of the log into the
    zero tolerance (finite differences of a sampled profile are exact to rounding).
    """
    vel, acc = signals.ref_vel, signals.ref_acc
    v_tol = rel_tol * max(float(np.max(np.abs(vel))), 1e-12)
    a_tol = rel_tol * max(float(np.max(np.abs(acc))), 1e-12)
    moving = np.any(np.abs(vel) > v_tol, axis=1) | np.any(np.abs(acc) > a_tol, axis=1)
    cruising = moving & np.all(np.abs(acc) <= a_tol, axis=1)
    phase = np.zeros(len(signals), dtype=np.int8)
    phase[moving] = 1
    phase[cruising] = 2
    n_settle = int(round(float(settling_time) * signals.fs))
    if n_settle > 0:
        ends = np.nonzero(moving[:-1] & ~moving[1:])[0] + 1
        for e in ends:
            stop = e
            while stop < len(phase) and stop < e + n_settle and not moving[stop]:
                stop += 1
            phase[e:stop] = 3
    return phase


def display_band(
    x: FloatArray, segments: Sequence[tuple[int, int]], fs: float, cutoff_hz: float, order: int = 4
) -> FloatArray:
    """Zero-phase low-pass of ``x`` (T x k) on each valid segment, NaN elsewhere."""
    out = np.full(x.shape, np.nan)
    cutoff = min(float(cutoff_hz), 0.45 * fs)
    sos = scipy.signal.butter(order, cutoff, fs=fs, output="sos")
    pad = int(6 * fs / cutoff)
    for a, b in segments:
        seg = x[a:b]
        if b - a > 3 * (2 * order + 1):
            # Even (mirror) padding: odd padding doubles the first sample, and with the
            # broadband sensor noise of f_eq that makes edge spikes.
            out[a:b] = scipy.signal.sosfiltfilt(
                sos, seg, axis=0, padtype="even", padlen=min(pad, b - a - 1)
            )
        else:
            out[a:b] = seg
    return out


def _rms(x: FloatArray, axis: int = 0) -> FloatArray:
    return np.sqrt(np.nanmean(x**2, axis=axis)) if x.size else np.full(x.shape[1:], np.nan)


def by_axis(
    error_gap: FloatArray,
    force_display: FloatArray,
    segments: Sequence[tuple[int, int]],
    excess_ratio: FloatArray,
    present: Sequence[str],
) -> dict[str, dict[str, float]]:
    """Per axis: error-gap rms [m / rad], display-band force rms [N / N m], excess."""
    mask = runs_to_mask(segments, len(error_gap))
    out = {}
    for i, a in enumerate(AXIS_NAMES):
        out[a] = {
            "error_rms": float(_rms(error_gap[mask, i])),
            "error_peak": float(np.nanmax(np.abs(error_gap[mask, i]))) if mask.any() else math.nan,
            "force_rms": float(_rms(force_display[mask, i])),
            "excess_over_noise": float(excess_ratio[i]),
            "gap_present": a in present,
        }
    return out


def by_phase(
    phase: NDArray[np.int8],
    error_gap: FloatArray,
    force_display: FloatArray,
    segments: Sequence[tuple[int, int]],
) -> dict[str, dict[str, Any]]:
    """Per phase: share of samples, error-gap rms and display-band force rms per axis."""
    mask = runs_to_mask(segments, len(phase))
    total = int(mask.sum())
    out: dict[str, dict[str, Any]] = {}
    for label, name in PHASE_NAMES.items():
        m = mask & (phase == label)
        count = int(m.sum())
        out[name] = {
            "fraction": count / total if total else 0.0,
            "samples": count,
            "error_rms": {
                a: float(_rms(error_gap[m, i])) if count else None for i, a in enumerate(AXIS_NAMES)
            },
            "force_rms": {
                a: float(_rms(force_display[m, i])) if count else None
                for i, a in enumerate(AXIS_NAMES)
            },
        }
    return out


def _band_powers(
    x: FloatArray, segments: Sequence[tuple[int, int]], fs: float, edges: Sequence[float]
) -> FloatArray:
    """Mean square of ``x`` (T x 6) per band (n_bands, 6), Parseval per segment."""
    n_bands = len(edges) - 1
    acc = np.zeros((n_bands, x.shape[1]))
    total_len = 0
    for a, b in segments:
        seg = np.nan_to_num(x[a:b])
        length = b - a
        spec = np.fft.rfft(seg, axis=0)
        f = np.fft.rfftfreq(length, d=1.0 / fs)
        w = np.full(len(f), 2.0)
        w[0] = 1.0
        if length % 2 == 0:
            w[-1] = 1.0
        p = w[:, None] * np.abs(spec) ** 2 / length**2
        for j in range(n_bands):
            sel = (f >= edges[j]) & (f < edges[j + 1])
            acc[j] += p[sel].sum(axis=0) * length
        total_len += length
    return acc / max(total_len, 1)


def _edges(bands: Sequence[float], fs: float) -> list[float]:
    edges = [float(b) for b in bands]
    edges = [e if math.isfinite(e) else fs for e in edges]
    if edges[-1] < fs / 2:
        edges.append(fs)
    edges[-1] = max(edges[-1], fs)
    return edges


def _band_name(lo: float, hi: float, fs: float) -> str:
    if lo == 0:
        return f"<{hi:g} Hz"
    if hi >= fs / 2:
        return f">{lo:g} Hz"
    return f"{lo:g}-{hi:g} Hz"


def by_band(
    force: FloatArray,
    error_gap: FloatArray,
    segments: Sequence[tuple[int, int]],
    fs: float,
    noise: NoiseModel,
    bands: Sequence[float] = (0.0, 1.0, 5.0, 20.0, 100.0, math.inf),
) -> dict[str, dict[str, dict[str, float]]]:
    """Per axis and band: force rms, its noise-model rms, the excess share, error rms."""
    edges = _edges(bands, fs)
    pf = _band_powers(force, segments, fs, edges)
    pe = _band_powers(error_gap, segments, fs, edges)
    noise_p = np.stack([noise.band_variance(edges[j], edges[j + 1]) for j in range(len(edges) - 1)])
    excess = np.maximum(pf - noise_p, 0.0)
    excess_total = excess.sum(axis=0)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for i, a in enumerate(AXIS_NAMES):
        rows = {}
        for j in range(len(edges) - 1):
            rows[_band_name(edges[j], edges[j + 1], fs)] = {
                "force_rms": float(np.sqrt(pf[j, i])),
                "noise_rms": float(np.sqrt(noise_p[j, i])),
                "excess_fraction": float(excess[j, i] / excess_total[i])
                if excess_total[i] > 0
                else 0.0,
                "error_rms": float(np.sqrt(pe[j, i])),
            }
        out[a] = rows
    return out


def by_space(
    signals: Signals,
    force_display: FloatArray,
    segments: Sequence[tuple[int, int]],
    bin_size: float = 0.002,
    axis: int = 2,
) -> dict[str, Any]:
    """Binned x-y map (measured in-plane position) of one axis' display-band force gap."""
    mask = runs_to_mask(segments, len(signals)) & np.isfinite(force_display[:, axis])
    xy = signals.q[:, :2]
    if not mask.any():
        return {
            "axis": AXIS_NAMES[axis],
            "bin_size": bin_size,
            "x": [],
            "y": [],
            "mean": [],
            "count": [],
        }
    lo = np.floor(xy[mask].min(axis=0) / bin_size) * bin_size
    hi = np.ceil(xy[mask].max(axis=0) / bin_size) * bin_size + bin_size
    nx = max(int(round((hi[0] - lo[0]) / bin_size)), 1)
    ny = max(int(round((hi[1] - lo[1]) / bin_size)), 1)
    ix = np.clip(((xy[mask, 0] - lo[0]) / bin_size).astype(int), 0, nx - 1)
    iy = np.clip(((xy[mask, 1] - lo[1]) / bin_size).astype(int), 0, ny - 1)
    total = np.zeros((ny, nx))
    count = np.zeros((ny, nx))
    np.add.at(total, (iy, ix), force_display[mask, axis])
    np.add.at(count, (iy, ix), 1.0)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return {
        "axis": AXIS_NAMES[axis],
        "bin_size": bin_size,
        "x": (lo[0] + (np.arange(nx) + 0.5) * bin_size).tolist(),
        "y": (lo[1] + (np.arange(ny) + 0.5) * bin_size).tolist(),
        "mean": [[None if not np.isfinite(v) else float(v) for v in row] for row in mean],
        "count": count.astype(int).tolist(),
    }


def _r2(y: FloatArray, x: FloatArray) -> float:
    """R^2 of least squares of ``y`` on columns ``x`` plus a constant."""
    design = np.column_stack([x, np.ones(len(y))])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    r = y - design @ coef
    ss = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - float(np.sum(r**2)) / ss if ss > 0 else 0.0


def estimate_pitch(
    signals: Signals,
    z_gap: FloatArray,
    mask: NDArray[np.bool_],
    pitch_range: Sequence[float] = (0.015, 0.04),
) -> tuple[float, float]:
    """Pitch [m] of a periodic-in-position z gap: 1-D search of the fundamental's R^2.

    Regressors ``cos/sin(2 pi u / p), cos/sin(2 pi v / p)`` in the coil frame; coarse
    log grid then a bounded refinement. Returns ``(pitch, R^2)``.
    """
    u, v = translator_in_coil_frame(signals.q[:, :2], signals.q_cm)
    u, v, y = u[mask], v[mask], z_gap[mask]
    if len(y) < 16 or float(np.std(y)) == 0.0:
        return math.nan, 0.0

    def neg_r2(p: float) -> float:
        k = 2 * math.pi / p
        x = np.column_stack([np.cos(k * u), np.sin(k * u), np.cos(k * v), np.sin(k * v)])
        return -_r2(y, x)

    grid = np.geomspace(float(pitch_range[0]), float(pitch_range[1]), 49)
    vals = [neg_r2(p) for p in grid]
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    best_p, best_v = float(grid[i]), float(vals[i])
    if b > a:
        res = scipy.optimize.minimize_scalar(neg_r2, bounds=(a, b), method="bounded")
        if res.fun < best_v:
            best_p, best_v = float(res.x), float(res.fun)
    return best_p, -best_v


def coherence(
    signals: Signals,
    force_display: FloatArray,
    segments: Sequence[tuple[int, int]],
    cutoff_hz: float,
    pitch_range: Sequence[float] = (0.015, 0.04),
    axes: Sequence[int] = (0, 1, 2),
) -> dict[str, Any]:
    """Correlation of the display-band gap with candidate regressors, per axis.

    Regressors: position harmonics at the pitch estimated from the z gap (multiple R^2 of
    the four fundamentals), reference velocity, speed^2, acceleration and jerk (x, y),
    commanded force (x, y, z, rx, ry; not the axis' own: that is the loop's response to
    the gap), coil/metrology pose (6) and time. Each regressor is put
    through the same display low-pass; ``r`` is Pearson's correlation on valid samples.
    """
    n = len(signals)
    mask = runs_to_mask(segments, n) & np.all(np.isfinite(force_display), axis=1)
    pitch, r2_pitch = estimate_pitch(signals, force_display[:, 2], mask, pitch_range)
    speed2 = (signals.ref_vel[:, 0] ** 2 + signals.ref_vel[:, 1] ** 2)[:, None]
    regs = {
        "vel_x": signals.ref_vel[:, 0],
        "vel_y": signals.ref_vel[:, 1],
        "speed_sq": speed2[:, 0],
        "acc_x": signals.ref_acc[:, 0],
        "acc_y": signals.ref_acc[:, 1],
        "jerk_x": signals.ref_jerk[:, 0],
        "jerk_y": signals.ref_jerk[:, 1],
        "f_cmd_x": signals.f_cmd[:, 0],
        "f_cmd_y": signals.f_cmd[:, 1],
        "f_cmd_z": signals.f_cmd[:, 2],
        "f_cmd_rx": signals.f_cmd[:, 3],
        "f_cmd_ry": signals.f_cmd[:, 4],
        **{
            f"q_cm_{name}": signals.q_cm[:, j]
            for j, name in enumerate(("x", "y", "z", "chi", "psi", "zeta"))
        },
        "time": signals.t - signals.t.mean(),
    }
    names = list(regs)
    raw = np.column_stack([regs[k] for k in names])
    filt = display_band(raw, segments, signals.fs, cutoff_hz)
    harmonics = None
    if math.isfinite(pitch):
        u, v = translator_in_coil_frame(signals.q[:, :2], signals.q_cm)
        k = 2 * math.pi / pitch
        harmonics = display_band(
            np.column_stack([np.cos(k * u), np.sin(k * u), np.cos(k * v), np.sin(k * v)]),
            segments,
            signals.fs,
            cutoff_hz,
        )
    out: dict[str, Any] = {"pitch_estimate_m": pitch, "pitch_r2_z": r2_pitch, "axes": {}}
    for i in axes:
        y = force_display[mask, i]
        rows = {}
        sy = float(np.std(y))
        for j, name in enumerate(names):
            if name == f"f_cmd_{AXIS_NAMES[i]}":
                # An axis' own command is the loop's response to its gap (r ~ -1 for any
                # gap the integrator holds): not evidence of a cause.
                continue
            x = filt[mask, j]
            sx = float(np.std(x))
            rows[name] = float(np.corrcoef(x, y)[0, 1]) if sx > 0 and sy > 0 else 0.0
        if harmonics is not None and sy > 0:
            rows["pitch_harmonics_r2"] = _r2(y, harmonics[mask])
        ranked = sorted(
            ((k, v) for k, v in rows.items() if k != "pitch_harmonics_r2"),
            key=lambda kv: -abs(kv[1]),
        )
        out["axes"][AXIS_NAMES[i]] = {
            "correlation": rows,
            "strongest": [k for k, _ in ranked[:3]],
        }
    return out


def localization(
    signals: Signals,
    phase: NDArray[np.int8],
    error_gap: FloatArray,
    force: FloatArray,
    segments: Sequence[tuple[int, int]],
    noise: NoiseModel,
    excess_ratio: FloatArray,
    present: Sequence[str],
    cfg: LocalizeSection | Any = None,
) -> tuple[dict[str, Any], FloatArray]:
    """All localizations of one part; returns ``(dict, display-band force)``.

    ``cfg`` is ``gap.localize`` (:class:`~napas_gpt.gap.config.LocalizeSection` or a
    mapping of its keys).
    """
    cfg = section(LocalizeSection, cfg, "gap.localize")
    cutoff = float(cfg.display_lowpass_hz)
    fd = display_band(np.nan_to_num(force), segments, signals.fs, cutoff)
    out = {
        "by_axis": by_axis(error_gap, fd, segments, excess_ratio, present),
        "by_phase": by_phase(phase, error_gap, fd, segments),
        "by_band": by_band(
            np.nan_to_num(force),
            np.nan_to_num(error_gap),
            segments,
            signals.fs,
            noise,
            [float(b) for b in cfg.bands],
        ),
        "by_space": by_space(signals, fd, segments, float(cfg.space_bin)),
        "coherence": coherence(
            signals, fd, segments, cutoff, tuple(float(p) for p in cfg.pitch_range)
        ),
    }
    return out, fd
