"""Spatial analysis of grid force maps (paper Figs. 3-4): gridding, 2D FFT, dominant pitch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from napas_gpt.data.dataset import GridDataset
from napas_gpt.errors import NapasError


@dataclass
class ForceMap:
    """y on a regular x-y grid (NaN where a repetition has no point)."""

    x: np.ndarray  # (nx,) m
    y: np.ndarray  # (ny,) m
    values: np.ndarray  # (ny, nx) N

    @property
    def step(self) -> float:
        return float(np.median(np.diff(self.x)))


def grid_values(xy: np.ndarray, values: np.ndarray, *, resolution: float = 1e-4) -> ForceMap:
    """Arrange scattered values at grid positions ``xy`` (P x 2, m) on a regular grid.

    Points are snapped by rounding to ``resolution`` (m), which absorbs the interferometer
    noise of measured positions.
    """
    kx = np.round(xy[:, 0] / resolution).astype(np.int64)
    ky = np.round(xy[:, 1] / resolution).astype(np.int64)
    ux, ix = np.unique(kx, return_inverse=True)
    uy, iy = np.unique(ky, return_inverse=True)
    grid = np.full((len(uy), len(ux)), np.nan)
    grid[iy, ix] = values
    return ForceMap(ux * resolution, uy * resolution, grid)


def force_map(ds: GridDataset, experiment: int, *, resolution: float = 1e-4) -> ForceMap:
    """One repetition's target y = fz_ff - fz on its x-y grid."""
    m = ds.experiment == experiment
    if not m.any():
        raise NapasError(f"{ds.source}: no repetition {experiment} (has {ds.experiments.tolist()})")
    return grid_values(ds.w[m, :2], ds.y[m], resolution=resolution)


@dataclass
class Spectrum:
    """Amplitude spectrum of a force map over spatial frequency (cycles/m)."""

    fx: np.ndarray
    fy: np.ndarray
    amplitude: np.ndarray  # (len(fy), len(fx))
    dominant_period: float  # m
    dominant_frequency: tuple[float, float]  # (fx, fy) cycles/m at the peak


def spatial_spectrum(
    fmap: ForceMap, *, pad: int = 16, min_period: float = 0.005, max_period: float = 0.08
) -> Spectrum:
    """2D FFT of a force map and its dominant spatial period.

    The map is detrended by a least-squares plane (the tilt trend would otherwise leak into
    low frequencies), Hann-windowed and zero-padded ``pad`` times: a 9 cm map holds only
    ~3 pitches, so the raw FFT bin spacing (11 cycles/m) is far too coarse for a 5 % period
    estimate. The peak is searched among periods in [min_period, max_period] m.
    """
    v = fmap.values
    if np.isnan(v).mean() > 0.2:
        raise NapasError("force map has more than 20 % missing grid points; cannot take a 2D FFT")
    if min(v.shape) < 4:
        raise NapasError(
            f"force map of {v.shape[1]} x {v.shape[0]} grid points is too small for a 2D FFT "
            "(needs >= 4 x 4)"
        )
    X, Y = np.meshgrid(fmap.x, fmap.y)
    ok = ~np.isnan(v)
    A = np.column_stack([np.ones(ok.sum()), X[ok], Y[ok]])
    coef, *_ = np.linalg.lstsq(A, v[ok], rcond=None)
    r = np.where(ok, v - (coef[0] + coef[1] * X + coef[2] * Y), 0.0)
    ny, nx = r.shape
    win = np.outer(np.hanning(ny), np.hanning(nx))
    F = np.fft.fftshift(np.fft.fft2(r * win, s=(pad * ny, pad * nx)))
    amp = np.abs(F) / win.sum() * 2.0
    step = fmap.step
    fx = np.fft.fftshift(np.fft.fftfreq(pad * nx, d=step))
    fy = np.fft.fftshift(np.fft.fftfreq(pad * ny, d=step))
    FX, FY = np.meshgrid(fx, fy)
    radius = np.hypot(FX, FY)
    band = (radius >= 1.0 / max_period) & (radius <= 1.0 / min_period)
    if not band.any():
        raise NapasError("spatial spectrum: no frequencies in the period search band")
    masked = np.where(band, amp, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(masked)), amp.shape)
    return Spectrum(fx, fy, amp, float(1.0 / radius[iy, ix]), (float(fx[ix]), float(fy[iy])))


def estimate_pitch(ds: GridDataset, experiments: list[int] | None = None) -> float:
    """Dominant spatial period (m), the median over repetitions (period initialisation)."""
    exps = ds.experiments.tolist() if experiments is None else experiments
    return float(np.median([spatial_spectrum(force_map(ds, int(e))).dominant_period for e in exps]))
