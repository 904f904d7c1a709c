r"""The noise floor of the equivalent force, estimated from the data, and its whitening.

Noise model
-----------
Without any gap, the equivalent force :math:`A f_\mathrm{eq}` of a log is noise: white
force noise :math:`w` through the ZOH average :math:`A` and white position-sensor noise
:math:`n` through :math:`m D_2` (:mod:`napas_gpt.gap.equivalent_force`). Its one-sided PSD
per axis is therefore exactly

.. math::
    S(f) = \alpha \cos^2(\pi f / f_s) + \beta \,(2 \sin(\pi f / f_s))^4 ,
    \qquad \alpha, \beta \ge 0 .

:math:`\alpha, \beta` are fitted (non-negative least squares on the Welch PSD, relative
error) twice (:mod:`napas_gpt.gap.selection`): first in a high-frequency band (250 Hz to
0.45 f_s) of the raw gap, where physical gaps are negligible (these weights only serve the
next step); then on the *residual* of a fit of the whole candidate library to the training
part, in 20 Hz to 0.45 f_s: with the in-library gaps removed the band can reach down to
where the white part dominates, and an in-library effect with broadband content (a
sampled interferometer nonlinearity, the feedback-noise part of a delay) does not inflate
the floor. A gap outside the library above 20 Hz would raise it (conservative).

Weighting
---------
The fit is generalised least squares: the gap and every candidate's signature are
whitened per axis by :math:`|W(f)| = \sqrt{2 / (f_s S_\mathrm{eff}(f))}`, with
:math:`S_\mathrm{eff}(f) = S(f) + S(f_c)`: the corner level at ``weight_corner_hz``
:math:`f_c` keeps DC from unbounded weight. ``S_eff`` is a Laurent polynomial of degree 2
in :math:`z`, so ``W`` is a causal AR(2) filter (its minimum-phase spectral factor), run
per valid segment from the steady state of its initial level, the first samples (the
filter's memory) dropped. In whitened units pure noise has variance ``v_a <= 1`` per
sample and axis, and the axes are pooled by their noise level.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize
import scipy.signal

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError

__all__ = ["NoiseModel", "Whitener", "estimate_noise", "segment_psd"]


def _shapes(f: FloatArray, fs: float) -> tuple[FloatArray, FloatArray]:
    x = np.pi * np.asarray(f, dtype=np.float64) / fs
    return np.cos(x) ** 2, (2.0 * np.sin(x)) ** 4


@dataclass
class NoiseModel:
    """Per-axis stationary noise PSD of the equivalent force (module docstring).

    Attributes:
        fs: sample rate [Hz].
        white: alpha (6,), white-force part [N^2/Hz] (N m for rotations).
        sensor: beta (6,), sensor part [N^2/Hz] multiplying (2 sin(pi f / fs))^4.
        corner_hz: weighting corner f_c.
        floor: absolute PSD floor (6,) (keeps a noiseless axis finite).
        band_hz: the noise band the model was fitted in.
        misfit: rms of log10(model / measured PSD) in the band (6,), a quality check.
        source: what it was estimated from.
    """

    fs: float
    white: FloatArray
    sensor: FloatArray
    corner_hz: float
    floor: FloatArray
    band_hz: tuple[float, float]
    misfit: FloatArray
    source: str = "gap"

    def psd(self, f: FloatArray) -> FloatArray:
        """Model PSD S(f) (F, 6)."""
        c, s = _shapes(f, self.fs)
        return c[:, None] * self.white[None, :] + s[:, None] * self.sensor[None, :]

    def effective_psd(self, f: FloatArray) -> FloatArray:
        """S_eff = S + S(f_c) + floor (F, 6): smooth, so its spectral factor is short."""
        corner = self.psd(np.array([self.corner_hz]))
        return self.psd(f) + corner + self.floor[None, :]

    def whitening_filters(self) -> list[tuple[FloatArray, FloatArray]]:
        """Per axis ``(b, a)`` of the causal whitening filter ``sqrt(2/fs) / H(z)``.

        ``S_eff(e^{jw}) = c0 + 2 c1 cos w + 2 c2 cos 2w`` with ``c0 = alpha/2 + 6 beta +
        S_c``, ``c1 = alpha/4 - 4 beta``, ``c2 = beta`` (``S_c`` the corner level plus
        floor) is a Laurent polynomial; its minimum-phase spectral factor ``H`` (MA(2),
        roots inside the unit circle since S_eff > 0) gives ``|H|^2 = S_eff``, so
        ``1/H`` is a stable AR(2) whitening filter.
        """
        corner = self.psd(np.array([self.corner_hz]))[0]
        out = []
        for i in range(6):
            al, be = float(self.white[i]), float(self.sensor[i])
            sc = float(corner[i] + self.floor[i])
            c0, c1, c2 = al / 2.0 + 6.0 * be + sc, al / 4.0 - 4.0 * be, be
            poly = np.trim_zeros(np.array([c2, c1, c0, c1, c2]), "f")
            if len(poly) <= 1:
                h = np.array([1.0])
                gain = math.sqrt(c0)
            else:
                roots = np.roots(poly)
                inside = roots[np.abs(roots) < 1.0]
                h = np.real(np.poly(inside))
                # Match the DC level: S_eff(1) = gain^2 |H(1)|^2.
                gain = math.sqrt((c0 + 2 * c1 + 2 * c2) / float(np.sum(h)) ** 2)
            out.append((np.array([math.sqrt(2.0 / self.fs) / gain]), h))
        return out

    def whitened_psd(self, f: FloatArray, weights: NoiseModel | None = None) -> FloatArray:
        """PSD (F, 6) of this noise after the whitening of ``weights`` (default: itself).

        ``2 S / (fs S_eff,weights)``: 2 / fs (white, unit variance) where S = S_eff.
        """
        w = self if weights is None else weights
        return 2.0 * self.psd(f) / (self.fs * w.effective_psd(f))

    def _grid(self, n: int = 4097) -> FloatArray:
        return np.linspace(0.0, self.fs / 2.0, n)

    def whitened_variance(self, weights: NoiseModel | None = None) -> FloatArray:
        """Variance per sample of the whitened noise, v_a (6,)."""
        f = self._grid()
        return np.trapezoid(self.whitened_psd(f, weights), f, axis=0)

    def whitened_energy_std_per_sample(self, weights: NoiseModel | None = None) -> FloatArray:
        """sqrt(fs int S_w^2 df) (6,): std of sum(n_w^2) is this times sqrt(n)."""
        f = self._grid()
        return np.sqrt(self.fs * np.trapezoid(self.whitened_psd(f, weights) ** 2, f, axis=0))

    def band_variance(self, lo: float, hi: float) -> FloatArray:
        """Noise variance of the (unwhitened) equivalent force in [lo, hi] Hz (6,)."""
        hi = min(hi, self.fs / 2.0)
        if hi <= lo:
            return np.zeros(6)
        f = np.linspace(lo, hi, 1025)
        return np.trapezoid(self.psd(f), f, axis=0)

    def to_dict(self) -> dict[str, Any]:
        f = np.array([1.0, 10.0, 100.0])
        return {
            "model": "S(f) = white cos^2(pi f/fs) + sensor (2 sin(pi f/fs))^4 per axis",
            "band_hz": list(self.band_hz),
            "weight_corner_hz": self.corner_hz,
            "source": self.source,
            "axes": {
                a: {
                    "white_psd": float(self.white[i]),
                    "sensor_psd": float(self.sensor[i]),
                    "psd_at_1_10_100_hz": self.psd(f)[:, i].tolist(),
                    "rms_below_100_hz": float(math.sqrt(self.band_variance(0.0, 100.0)[i])),
                    "band_misfit_log10": float(self.misfit[i]),
                }
                for i, a in enumerate(AXIS_NAMES)
            },
        }


def segment_psd(
    x: FloatArray, segments: Sequence[tuple[int, int]], fs: float, nperseg: int
) -> tuple[FloatArray, FloatArray]:
    """Welch PSD (one-sided, Hann) of ``x`` (T x 6) averaged over valid segments.

    ``nperseg`` is lowered (powers of two, down to 64) until the segments give at least
    16 half-overlapping windows: short segments (a held-out block, a stretch between
    dropouts) must still average enough windows for a usable estimate.
    """

    def windows(m: int) -> int:
        return sum((b - a - m) // (m // 2) + 1 for a, b in segments if b - a >= m)

    longest = max((b - a for a, b in segments), default=0)
    if longest < 64:
        raise NapasError(
            f"noise floor: no valid segment of >= 64 samples (longest {longest}); "
            "too many NaN samples to estimate the noise"
        )
    nperseg = int(2 ** math.floor(math.log2(max(min(nperseg, longest), 64))))
    while nperseg > 64 and windows(nperseg) < 16:
        nperseg //= 2
    usable = [(a, b) for a, b in segments if b - a >= nperseg]
    total = None
    weight = 0.0
    f = None
    for a, b in usable:
        f, p = scipy.signal.welch(x[a:b], fs=fs, nperseg=nperseg, axis=0, detrend="linear")
        w = (b - a) / nperseg
        total = p * w if total is None else total + p * w
        weight += w
    return f, total / weight  # type: ignore[operator, return-value]


def estimate_noise(
    x: FloatArray,
    segments: Sequence[tuple[int, int]],
    fs: float,
    band_hz: Sequence[float] = (250.0, 0.45),
    corner_hz: float = 50.0,
    nperseg: int = 256,
    source: str = "gap",
) -> NoiseModel:
    """Fit the two-part noise model to ``x`` (T x 6) in the noise band.

    ``band_hz[1] < 1`` is a fraction of fs (default 0.45 fs). Non-negative least squares on
    the PSD relative to the model's level (iteratively reweighted), so every frequency bin
    counts equally and the estimate is unbiased.
    """
    lo = float(band_hz[0])
    hi = float(band_hz[1]) * fs if float(band_hz[1]) < 1.0 else float(band_hz[1])
    hi = min(hi, 0.49 * fs)
    if not lo < hi:
        lo, hi = 0.25 * fs, 0.45 * fs
    f, p = segment_psd(x, segments, fs, nperseg)
    sel = (f >= lo) & (f <= hi)
    if sel.sum() < 4:
        raise NapasError(
            f"noise floor: fewer than 4 PSD bins in the noise band [{lo:g}, {hi:g}] Hz "
            f"(fs {fs:g} Hz); set gap.noise.band_hz"
        )
    c, s = _shapes(f[sel], fs)
    white = np.zeros(6)
    sensor = np.zeros(6)
    misfit = np.zeros(6)
    floor = np.zeros(6)
    for a in range(6):
        pa = p[sel, a]
        level = float(np.mean(p[:, a]))
        floor[a] = max(1e-12 * level, 1e-300)
        if not level > 0:
            continue
        # Relative least squares, reweighted by the model: weighting by the measured PSD
        # itself biases the fit low (bins that came out high by chance count less).
        scale = np.maximum(pa, 1e-300)
        for _ in range(4):
            coef, _ = scipy.optimize.nnls(np.stack([c / scale, s / scale], axis=1), pa / scale)
            model = c * coef[0] + s * coef[1]
            if not np.all(model > 0):
                break
            scale = model
        white[a], sensor[a] = coef
        model = c * coef[0] + s * coef[1]
        ok = (model > 0) & (pa > 0)
        misfit[a] = float(np.sqrt(np.mean(np.log10(model[ok] / pa[ok]) ** 2))) if ok.any() else 0.0
    return NoiseModel(
        fs=fs,
        white=white,
        sensor=sensor,
        corner_hz=float(corner_hz),
        floor=floor,
        band_hz=(lo, hi),
        misfit=misfit,
        source=source,
    )


# --------------------------------------------------------------------------------------
# Whitening
# --------------------------------------------------------------------------------------


class Whitener:
    """Causal per-axis whitening (AR(2) spectral factor) of the valid segments.

    Each segment starts from the filter's steady state for its initial level (a constant
    gap is whitened without a start transient), and its first ``burn_in`` outputs are
    dropped: the whitened noise depends on the noise before the segment start (1/H
    integrates the m D2 n sensor noise back to ~n), which a causal filter cannot know.
    ``burn_in`` is the decay of the slowest pole to 1e-3. The kept rows of all segments
    are concatenated (``kept``: their log sample ranges).
    """

    #: Samples averaged for the initial level of a segment.
    lead = 64

    def __init__(self, noise: NoiseModel, segments: Sequence[tuple[int, int]]) -> None:
        self.noise = noise
        self.filters = noise.whitening_filters()
        self._zi = [scipy.signal.lfilter_zi(b, a) for b, a in self.filters]
        radius = max(
            (float(np.max(np.abs(np.roots(a)))) for _, a in self.filters if len(a) > 1),
            default=0.0,
        )
        self.burn_in = int(math.ceil(math.log(1e-3) / math.log(radius))) if radius > 0 else 0
        self.segments = [(a, b) for a, b in segments if b - a > 2 * self.burn_in]
        self.kept = [(a + self.burn_in, b) for a, b in self.segments]
        self.n = sum(b - a for a, b in self.kept)

    def axis(self, x: FloatArray, axis: int) -> FloatArray:
        """Whiten columns ``x`` (T, k) of one axis; returns (n, k)."""
        b, a = self.filters[axis]
        zi = self._zi[axis]
        out = np.empty((self.n,) + x.shape[1:])
        row = 0
        for s0, s1 in self.segments:
            seg = x[s0:s1]
            level = seg[: self.lead].mean(axis=0)
            init = zi.reshape((-1,) + (1,) * (seg.ndim - 1)) * level
            white, _ = scipy.signal.lfilter(b, a, seg, axis=0, zi=init)
            keep = s1 - s0 - self.burn_in
            out[row : row + keep] = white[self.burn_in :]
            row += keep
        return out

    def __call__(self, x: FloatArray) -> FloatArray:
        """Whiten ``x`` (T, 6) -> (n, 6)."""
        return np.stack([self.axis(x[:, i], i) for i in range(6)], axis=1)
