r"""Attribution: fit candidates to the gap, rank them on held-out data, decide significance.

Noise model (estimated from the data)
-------------------------------------
Without any gap, the equivalent force :math:`A f_\mathrm{eq}` of a log is noise: white
force noise :math:`w` through the ZOH average :math:`A` and white position-sensor noise
:math:`n` through :math:`m D_2` (:mod:`napas_gpt.gap.replay`). Its one-sided PSD per axis
is therefore exactly

.. math::
    S(f) = \alpha \cos^2(\pi f / f_s) + \beta \,(2 \sin(\pi f / f_s))^4 ,
    \qquad \alpha, \beta \ge 0 .

:math:`\alpha, \beta` are fitted (non-negative least squares on the Welch PSD, relative
error) twice: first in a high-frequency band (250 Hz to 0.45 f_s) of the raw gap, where
physical gaps are negligible (these weights only serve the next step); then on the
*residual* of a fit of the whole candidate library to the training part, in 20 Hz to
0.45 f_s: with the in-library gaps removed the band can reach down to where the white part
dominates, and an in-library effect with broadband content (a sampled interferometer
nonlinearity, the feedback-noise part of a delay) does not inflate the floor. A gap
outside the library above 20 Hz would raise it (conservative).

Weighting
---------
The fit is generalised least squares: the gap and every candidate's signature are
whitened per axis by :math:`|W(f)| = \sqrt{2 / (f_s S_\mathrm{eff}(f))}`, with
:math:`S_\mathrm{eff}(f) = S(f) + S(f_c)`: the corner level at ``weight_corner_hz``
:math:`f_c` keeps DC from unbounded weight. ``S_eff`` is a Laurent polynomial of degree 2
in :math:`z`, so ``W`` is a causal AR(2) filter (its minimum-phase spectral factor), run
per valid segment from the steady state of its initial level, the first samples (the
filter's memory) dropped. In whitened units pure noise has variance ``v_a <= 1`` per
sample and axis, and the axes are pooled by their noise level. Each part (training,
held-out) gets its own noise floor (its library residual), so held-out energies are
compared with the floor of the same noise realisation.

Significance rule
-----------------
Held-out data decide. With ``SS`` the held-out whitened gap energy, ``N`` its noise part
(noise floor), ``sigma_E`` the standard deviation of the noise energy and ``z`` =
``z_critical`` (default 5):

* a *gap is present* on an axis if its held-out (or training) excess energy
  ``SS_a - N_a > z sigma_E,a + gap_excess_min N_a`` (default 5 %);
* greedy forward selection: each step refits every remaining candidate jointly with the
  selected ones on the training part and takes the one that most lowers the held-out
  residual energy ``SSR``; it is accepted if the improvement ``D = SSR_old - SSR_new``
  passes (1) ``D / (2 sqrt(var(p . n))) > z``: ``p`` is the change of the held-out
  prediction, ``var(p . n) = int S_w |P(f)|^2 df`` (4x zero-padded, so a DC regressor
  sees the noise its segments' edges let in) is what the noise alone can give;
  (2) ``D >= min_step_fraction max(SSR_old - N, z sigma_E)`` (default 20 %): it explains
  a real share of what is left, which is not known better than ``z sigma_E``; and
  (3) the candidate fitted alone also lowers the held-out energy with (1): a term that
  only mops up the misfit of another effect is not a second effect. Selection stops at
  the first rejected step (or ``max_effects``);
* outcome: nothing selected and no gap present -> ``none``; nothing selected but a gap,
  or the selected effects explain less than ``min_explained`` (50 %) of a clearly present
  held-out gap -> ``unexplained`` (the partial candidates are listed, never asserted);
  else the first selected effect is ``top_effect``.

``explained_heldout_pct`` = 100 D / E: the share of the held-out gap above the noise floor,
``E = max(SS - N, best significant single D, z sigma_E)``, that a candidate fitted on the
training part removes (E is at least what the best candidate removes: near the detection
limit the excess estimate is noisier than a good candidate's gain).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft
import scipy.optimize
import scipy.signal
from numpy.typing import NDArray

from napas_gpt.data.log import AXES
from napas_gpt.errors import NapasError
from napas_gpt.gap.candidates import Candidate, FittedCandidate, Signals
from napas_gpt.gap.replay import force_to_gap_domain

FloatArray = NDArray[np.float64]

__all__ = [
    "Attribution",
    "NoiseModel",
    "PartData",
    "RankRow",
    "Whitener",
    "attribute",
    "estimate_noise",
    "mask_segments",
    "segments_of",
]


# --------------------------------------------------------------------------------------
# Segments
# --------------------------------------------------------------------------------------


def mask_segments(mask: NDArray[np.bool_], min_length: int) -> list[tuple[int, int]]:
    """Runs ``[a, b)`` of true ``mask`` samples at least ``min_length`` long."""
    edges = np.diff(np.r_[0, np.asarray(mask, dtype=int), 0])
    starts = np.nonzero(edges == 1)[0]
    stops = np.nonzero(edges == -1)[0]
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a >= min_length]


def segments_of(
    valid: NDArray[np.bool_], start: int, stop: int, min_length: int
) -> list[tuple[int, int]]:
    """Runs ``[a, b)`` of ``valid`` inside ``[start, stop)`` at least ``min_length`` long."""
    v = np.zeros(len(valid), dtype=bool)
    v[start:stop] = valid[start:stop]
    edges = np.diff(np.r_[0, v.astype(int), 0])
    starts = np.nonzero(edges == 1)[0]
    stops = np.nonzero(edges == -1)[0]
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a >= min_length]


# --------------------------------------------------------------------------------------
# Noise model
# --------------------------------------------------------------------------------------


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

    def whitening(self, f: FloatArray) -> FloatArray:
        """|W(f)| (F, 6): unit-variance output for white S_eff."""
        return np.sqrt(2.0 / (self.fs * self.effective_psd(f)))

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
                for i, a in enumerate(AXES)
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


# --------------------------------------------------------------------------------------
# Parts (training / held-out data) and linear fits
# --------------------------------------------------------------------------------------


@dataclass
class Block:
    """A candidate's whitened signature on one part, stored per active axis.

    ``free[a]`` is (n, p) for each axis ``a`` where any column is non-zero; ``offset[a]``
    (n,) the fixed (gain-1) part; ``p`` the number of free columns.
    """

    free: dict[int, FloatArray]
    offset: dict[int, FloatArray]
    p: int


@dataclass
class PartData:
    """One stretch of data for fitting or evaluation (the training or held-out part).

    ``target`` is the equivalent force of the gap (T x 6, NaN where invalid) of the whole
    log the part belongs to; ``segments`` select the part's valid samples.
    """

    name: str
    signals: Signals
    target: FloatArray
    segments: list[tuple[int, int]]
    whitener: Whitener | None = None
    y: FloatArray | None = None  # whitened target (n, 6)
    floor: NoiseModel | None = None  # this part's own noise floor (default: the weights')
    _gram: dict = field(default_factory=dict, repr=False)

    @property
    def noise_floor(self) -> NoiseModel:
        if self.floor is not None:
            return self.floor
        assert self.whitener is not None
        return self.whitener.noise

    @property
    def n(self) -> int:
        """Rows used: the whitened (burn-in trimmed) samples, else the valid samples."""
        if self.whitener is not None:
            return self.whitener.n
        return sum(b - a for a, b in self.segments)

    @property
    def kept(self) -> list[tuple[int, int]]:
        """Log sample ranges of the rows (after the whitening burn-in)."""
        return self.whitener.kept if self.whitener is not None else list(self.segments)

    def prepare(self, noise: NoiseModel) -> None:
        self.whitener = Whitener(noise, self.segments)
        self.y = self.whitener(np.where(np.isfinite(self.target), self.target, 0.0))
        self._gram = {}

    def block(self, term_columns: FloatArray, offset: FloatArray | None, enters: str) -> Block:
        """Map a basis (T, 6, p) + offset (T, 6) to the whitened gap domain, per axis."""
        assert self.whitener is not None
        masses, ts = self.signals.masses, self.signals.ts
        p = term_columns.shape[2]
        free: dict[int, FloatArray] = {}
        off: dict[int, FloatArray] = {}
        for a in range(6):
            cols = term_columns[:, a, :]
            if p and np.any(cols != 0.0):
                mapped = _to_gap_domain(cols, enters, masses[a], ts)
                free[a] = self.whitener.axis(mapped, a)
            if offset is not None and np.any(offset[:, a] != 0.0):
                mapped = _to_gap_domain(offset[:, a : a + 1], enters, masses[a], ts)
                off[a] = np.ascontiguousarray(self.whitener.axis(mapped, a)[:, 0])
        return Block(free, off, p)


def _to_gap_domain(x: FloatArray, enters: str, mass: float, ts: float) -> FloatArray:
    """One axis' columns (T, k) through A (force) or m D2 (measurement); NaN head -> 0."""
    out = np.zeros_like(x)
    if enters == "force":
        out[2:] = 0.5 * (x[1:-1] + x[:-2])
    elif enters == "measurement":
        out[2:] = mass * (x[2:] - 2.0 * x[1:-1] + x[:-2]) / ts**2
    else:
        raise NapasError(f"candidate term enters {enters!r}; expected 'force' or 'measurement'")
    return out


def candidate_block(cand: Candidate, nonlinear: Mapping[str, float], part: PartData) -> Block:
    basis = cand.basis(part.signals, nonlinear)
    if basis.columns.shape[0] != len(part.signals):
        raise NapasError(
            f"candidate {cand.name}: basis has {basis.columns.shape[0]} samples, "
            f"log has {len(part.signals)}"
        )
    if not np.all(np.isfinite(basis.columns)) or (
        basis.offset is not None and not np.all(np.isfinite(basis.offset))
    ):
        raise NapasError(f"candidate {cand.name}: basis has non-finite values")
    return part.block(basis.columns, basis.offset, cand.enters)


class LinearFit:
    """Joint least squares of blocks on one part via cached per-axis Gram products.

    With free columns F, fixed offset o and target y (all whitened, stacked over axes):
    ``theta = argmin |y - o - F theta|^2``, solved from ``F'F``, ``F'(y - o)`` with the
    columns scaled to unit norm (min-norm for collinear columns).
    """

    def __init__(self, part: PartData) -> None:
        assert part.y is not None
        self.part = part
        self.y = part.y
        self.cache = part._gram
        if "yy" not in self.cache:
            self.cache["yy"] = float(np.sum(self.y**2))
            # Contiguous per-axis columns: a strided column dot is ~1000x slower.
            self.cache["ycols"] = [np.ascontiguousarray(self.y[:, a]) for a in range(6)]
        self.ycols = self.cache["ycols"]

    def _ff(self, i: int, bi: Block, j: int, bj: Block) -> FloatArray:
        key = ("ff", i, j)
        if key not in self.cache:
            g = np.zeros((bi.p, bj.p))
            for a in set(bi.free) & set(bj.free):
                g += bi.free[a].T @ bj.free[a]
            self.cache[key] = g
        return self.cache[key]

    def _fo(self, i: int, bi: Block, j: int, bj: Block) -> FloatArray:
        key = ("fo", i, j)
        if key not in self.cache:
            g = np.zeros(bi.p)
            for a in set(bi.free) & set(bj.offset):
                g += bi.free[a].T @ bj.offset[a]
            self.cache[key] = g
        return self.cache[key]

    def _oo(self, i: int, bi: Block, j: int, bj: Block) -> float:
        key = ("oo", min(i, j), max(i, j))
        if key not in self.cache:
            self.cache[key] = float(
                sum(bi.offset[a] @ bj.offset[a] for a in set(bi.offset) & set(bj.offset))
            )
        return self.cache[key]

    def _fy(self, i: int, b: Block) -> FloatArray:
        key = ("fy", i)
        if key not in self.cache:
            g = np.zeros(b.p)
            for a, m in b.free.items():
                g += m.T @ self.ycols[a]
            self.cache[key] = g
        return self.cache[key]

    def _oy(self, i: int, b: Block) -> float:
        key = ("oy", i)
        if key not in self.cache:
            self.cache[key] = float(sum(v @ self.ycols[a] for a, v in b.offset.items()))
        return self.cache[key]

    def normal_equations(self, blocks: Sequence[Block]) -> tuple[FloatArray, FloatArray, float]:
        """``(F'F, F'(y - o), |y - o|^2)`` of the stacked blocks."""
        ids = [id(b) for b in blocks]
        total = int(sum(b.p for b in blocks))
        g = np.zeros((total, total))
        r = np.zeros(total)
        oo = 0.0
        oy = 0.0
        for i, bi in zip(ids, blocks):
            oy += self._oy(i, bi)
            for j, bj in zip(ids, blocks):
                oo += self._oo(i, bi, j, bj)
        ri = 0
        for i, bi in zip(ids, blocks):
            if bi.p:
                rr = self._fy(i, bi).copy()
                ci = 0
                for j, bj in zip(ids, blocks):
                    if bj.p:
                        g[ri : ri + bi.p, ci : ci + bj.p] = self._ff(i, bi, j, bj)
                    rr -= self._fo(i, bi, j, bj)
                    ci += bj.p
                r[ri : ri + bi.p] = rr
            ri += bi.p
        return g, r, self.cache["yy"] - 2.0 * oy + oo

    def solve(self, blocks: Sequence[Block]) -> tuple[FloatArray, float]:
        """``(theta, ssr)`` of the joint fit of ``blocks`` on this part."""
        g, r, base = self.normal_equations(blocks)
        if g.shape[0] == 0:
            return np.zeros(0), max(base, 0.0)
        d = np.sqrt(np.maximum(np.diag(g), 0.0))
        d[d == 0] = 1.0
        theta_s, *_ = np.linalg.lstsq(g / np.outer(d, d), r / d, rcond=1e-12)
        theta = theta_s / d
        ssr = base - 2.0 * float(theta @ r) + float(theta @ g @ theta)
        return theta, max(ssr, 0.0)

    def standard_errors(
        self, blocks: Sequence[Block], theta: FloatArray, cluster_samples: int = 1000
    ) -> FloatArray:
        """Standard errors of ``theta`` (the fit of ``blocks`` on this part).

        The larger of two estimates, per parameter:

        * classical, ``sqrt(diag((F'F)^+) s_a^2)``: in whitened units noise is near unit
          variance; each parameter takes the largest per-axis residual variance ``s_a^2``
          over the axes its column enters;
        * block-robust (sandwich), ``(F'F)^+ (sum_c g_c g_c') (F'F)^+`` with
          ``g_c = F_c' r_c`` over consecutive blocks of ``cluster_samples`` rows: a residual
          with structure left in it (a slow misfit of the learned model, say) is correlated
          over many samples, which the classical estimate ignores and this one does not.
        """
        g, _, _ = self.normal_equations(blocks)
        p = g.shape[0]
        if p == 0:
            return np.zeros(0)
        d = np.sqrt(np.maximum(np.diag(g), 0.0))
        d[d == 0] = 1.0
        g_inv = np.linalg.pinv(g / np.outer(d, d), rcond=1e-12, hermitian=True)
        cov = g_inv / np.outer(d, d)
        n = self.part.n
        residual = self.y - predict_blocks(blocks, theta, n)
        axis_var = np.sum(residual**2, axis=0) / max(n, 1)
        scale = np.zeros(p)
        scores = np.zeros((n, p))  # per-row score F_row' r_row, summed over axes
        i = 0
        for b in blocks:
            for a, m in b.free.items():
                used = np.any(m != 0, axis=0)
                scale[i : i + b.p] = np.where(
                    used, np.maximum(scale[i : i + b.p], axis_var[a]), scale[i : i + b.p]
                )
                scores[:, i : i + b.p] += m * residual[:, a : a + 1]
            i += b.p
        classical = np.diag(cov) * scale
        length = max(int(cluster_samples), 1)
        cluster = np.add.reduceat(scores, np.arange(0, n, length), axis=0) / d
        robust_scaled = g_inv @ (cluster.T @ cluster) @ g_inv
        robust = np.diag(robust_scaled) / (d * d)
        std = np.sqrt(np.maximum(np.maximum(classical, robust), 0.0))
        # An unidentified direction (zero column) keeps an infinite error, not zero.
        std[np.diag(g) == 0] = math.inf
        return std

    def evaluate(self, blocks: Sequence[Block], theta: FloatArray) -> float:
        """Residual energy on this part of ``blocks`` with given ``theta`` (fitted elsewhere)."""
        g, r, base = self.normal_equations(blocks)
        if g.shape[0] == 0:
            return max(base, 0.0)
        return max(base - 2.0 * float(theta @ r) + float(theta @ g @ theta), 0.0)


def predict_blocks(blocks: Sequence[Block], theta: FloatArray, n: int) -> FloatArray:
    """Whitened prediction (n, 6) of ``blocks`` with stacked parameters ``theta``."""
    out = np.zeros((n, 6))
    i = 0
    for b in blocks:
        th = theta[i : i + b.p]
        for a, m in b.free.items():
            out[:, a] += m @ th
        for a, v in b.offset.items():
            out[:, a] += v
        i += b.p
    return out


def _split(theta: FloatArray, blocks: Sequence[Block]) -> list[FloatArray]:
    out, i = [], 0
    for b in blocks:
        out.append(theta[i : i + b.p])
        i += b.p
    return out


# --------------------------------------------------------------------------------------
# Nonlinear parameters
# --------------------------------------------------------------------------------------


@dataclass
class _Model:
    candidates: list[Candidate]
    nonlinear: list[dict[str, float]]

    def blocks(self, part: PartData, cache: dict) -> list[Block]:
        out = []
        for c, nl in zip(self.candidates, self.nonlinear):
            key = (part.name, c.name, tuple(sorted(nl.items())))
            if key not in cache:
                cache[key] = candidate_block(c, nl, part)
            out.append(cache[key])
        return out


def _train_ssr(blocks: list[Block], train: PartData) -> float:
    return LinearFit(train).solve(blocks)[1]


def search_nonlinear(
    cand: Candidate,
    start: Mapping[str, float] | None,
    others: list[Block],
    train: PartData,
    cache: dict,
    local: bool = False,
) -> dict[str, float]:
    """Bounded 1-D searches (coordinate-wise) of ``cand``'s nonlinear parameters.

    Coarse grid (:meth:`Candidate.nonlinear_grid`) then a bounded scalar minimisation in
    the best grid cell, minimising the joint *training* residual with ``others``.
    ``local`` skips the grid and refines around ``start`` (joint refinement).
    """
    bounds = cand.nonlinear_bounds()
    nl = {k: float((start or {}).get(k, 0.5 * (lo + hi))) for k, (lo, hi) in bounds.items()}
    for name, (lo, hi) in bounds.items():

        def objective(value: float, name: str = name) -> float:
            trial = dict(nl)
            trial[name] = float(value)
            key = (train.name, cand.name, tuple(sorted(trial.items())))
            if key not in cache:
                cache[key] = candidate_block(cand, trial, train)
            return _train_ssr(others + [cache[key]], train)

        if local:
            grid = cand.nonlinear_grid(name)
            step = float(np.median(np.diff(grid))) if len(grid) > 1 else (hi - lo) / 10
            a, b = max(lo, nl[name] - 2 * step), min(hi, nl[name] + 2 * step)
        else:
            grid = np.asarray(cand.nonlinear_grid(name), dtype=np.float64)
            values = [objective(g) for g in grid]
            i = int(np.argmin(values))
            a, b = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
            nl[name] = float(grid[i])
        if b > a:
            res = scipy.optimize.minimize_scalar(
                objective, bounds=(a, b), method="bounded", options={"xatol": (b - a) * 1e-4}
            )
            if res.fun <= objective(nl[name]):
                nl[name] = float(res.x)
    # Drop cached trial blocks of the training part for this candidate except the winner:
    # the cache (and the Gram products keyed by block id) would otherwise grow by the grid.
    keep = (train.name, cand.name, tuple(sorted(nl.items())))
    dropped = {
        id(cache[k]) for k in cache if k[0] == train.name and k[1] == cand.name and k != keep
    }
    for key in [k for k in cache if k[0] == train.name and k[1] == cand.name and k != keep]:
        del cache[key]
    if dropped:
        for key in [k for k in train._gram if isinstance(k, tuple) and (set(k[1:]) & dropped)]:
            del train._gram[key]
    return nl


# --------------------------------------------------------------------------------------
# Significance
# --------------------------------------------------------------------------------------


def _library_residual(model: _Model, part: PartData, cache: dict) -> FloatArray:
    """The part's gap minus the whole library fitted to it (force domain, lowered per axis)."""
    blocks = model.blocks(part, cache)
    theta, _ = LinearFit(part).solve(blocks)
    fitted = np.zeros_like(part.target)
    for c, nl, th in zip(model.candidates, model.nonlinear, _split(theta, blocks)):
        fitted += force_to_gap_domain(
            c.basis(part.signals, nl).evaluate(th), c.enters, part.signals.masses, part.signals.ts
        )
    target = np.where(np.isfinite(part.target), part.target, 0.0)
    return _lower_per_axis(
        target, target - np.where(np.isfinite(fitted), fitted, 0.0), part.segments
    )


def _noise_product_var(p: FloatArray, part: PartData) -> float:
    """var(sum_k p_k . n_k) for the whitened noise n of ``part`` (p: (n, 6) rows)."""
    assert part.whitener is not None
    noise, weights = part.noise_floor, part.whitener.noise
    total = 0.0
    row = 0
    for a, b in part.kept:
        seg = p[row : row + (b - a)]
        row += b - a
        length = seg.shape[0]
        # 4x zero padding: the integral runs over all frequencies, not only the DFT bins.
        # On the bins alone a constant p (a DC regressor such as the gain error) would
        # see no noise at all (the sensor noise has none at DC); between them, the side
        # lobes of the segment window pick up the noise near DC that its edges let in.
        n_fft = 4 * length
        spec = np.fft.rfft(seg, n=n_fft, axis=0)
        f = np.fft.rfftfreq(n_fft, d=1.0 / noise.fs)
        s_w = noise.whitened_psd(f, weights)
        weight = np.full(len(f), 2.0)
        weight[0] = 1.0
        weight[-1] = 1.0
        # var = int_0^{fs/2} S_w |P|^2 df, trapezoid on the zero-padded grid (df = fs/n_fft;
        # the one-sided factor 2 with halved end points is in `weight`).
        total += float(np.sum(weight[:, None] * s_w * np.abs(spec) ** 2) * noise.fs / n_fft / 2.0)
    return total


@dataclass
class PartStats:
    """Whitened energies of a part: gap ``ss`` and noise ``noise`` / ``noise_std`` per axis."""

    ss: FloatArray
    noise: FloatArray
    noise_std: FloatArray

    def excess(self) -> FloatArray:
        return self.ss - self.noise

    def present(self, z: float, min_fraction: float) -> NDArray[np.bool_]:
        return self.excess() > z * self.noise_std + min_fraction * self.noise


def part_stats(residual: FloatArray, part: PartData) -> PartStats:
    """Energies of whitened ``residual`` rows of ``part`` against the part's noise floor."""
    assert part.whitener is not None
    weights = part.whitener.noise
    v = part.noise_floor.whitened_variance(weights)
    s = part.noise_floor.whitened_energy_std_per_sample(weights)
    return PartStats(
        ss=np.sum(residual**2, axis=0),
        noise=v * part.n,
        noise_std=s * math.sqrt(part.n),
    )


# --------------------------------------------------------------------------------------
# Attribution
# --------------------------------------------------------------------------------------


@dataclass
class RankRow:
    """One candidate fitted alone: held-out and training explained shares, parameters."""

    effect: str
    kind: str
    explained_heldout_pct: float
    explained_heldout_total_pct: float
    explained_train_pct: float
    z_score: float
    significant: bool
    params: dict[str, float]
    per_axis_explained_pct: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return {
            "effect": self.effect,
            "kind": self.kind,
            "explained_heldout_pct": self.explained_heldout_pct,
            "explained_heldout_total_pct": self.explained_heldout_total_pct,
            "explained_train_pct": self.explained_train_pct,
            "z_score": self.z_score,
            "significant": self.significant,
            "params": self.params,
            "per_axis_explained_pct": self.per_axis_explained_pct,
        }


@dataclass
class Attribution:
    """Outcome of :func:`attribute` (see the module docstring for the rule)."""

    top_effect: str
    selected: list[FittedCandidate]
    partial: list[FittedCandidate]
    ranking: list[RankRow]
    steps: list[dict[str, Any]]
    noise: NoiseModel
    heldout_noise: NoiseModel
    heldout_stats: PartStats
    train_stats: PartStats
    gap_present_axes: list[str]
    explained_pct: float
    decision: str
    final_heldout_residual: FloatArray
    heldout_gap_energy: float = 0.0
    heldout_selected_gain: float = 0.0
    settings: dict[str, Any] = field(default_factory=dict)


def _lower_per_axis(
    raw: FloatArray, residual: FloatArray, segments: Sequence[tuple[int, int]]
) -> FloatArray:
    """Per axis, the gap or its library residual, whichever has less energy.

    Both contain the noise; the library fit can also *add* to an axis (the delay term acts
    on all axes with one delay, fitted where the gap is), and the floor is then estimated
    from the raw gap of that axis.
    """
    mask = np.zeros(len(raw), dtype=bool)
    for a, b in segments:
        mask[a:b] = True
    keep = np.sum(residual[mask] ** 2, axis=0) <= np.sum(raw[mask] ** 2, axis=0)
    return np.where(keep[None, :], residual, raw)


def _pct(num: float, den: float) -> float:
    return float(100.0 * num / den) if den > 0 else 0.0


def attribute(
    candidates: Sequence[Candidate],
    train: PartData,
    heldout: PartData,
    cfg: Mapping[str, Any],
) -> Attribution:
    """Fit, rank and select candidates (module docstring); ``cfg`` is ``gap.attribution``.

    Keys: ``noise`` (band_hz, nperseg for the first estimate on the raw gap;
    residual_band_hz, residual_nperseg for the final one on the library residual;
    weight_corner_hz) and ``significance``
    (z_critical, min_step_fraction, min_explained, gap_excess_min, max_effects).
    """
    noise_cfg = dict(cfg.get("noise", {}))
    sig = dict(cfg.get("significance", {}))
    z_crit = float(sig.get("z_critical", 5.0))
    min_step = float(sig.get("min_step_fraction", 0.2))
    min_explained = float(sig.get("min_explained", 0.5))
    excess_min = float(sig.get("gap_excess_min", 0.05))
    max_effects = int(sig.get("max_effects", 4))
    fs = train.signals.fs
    band = tuple(noise_cfg.get("band_hz", (250.0, 0.45)))
    corner = float(noise_cfg.get("weight_corner_hz", 50.0))
    nperseg = int(noise_cfg.get("nperseg", 256))
    res_band = tuple(noise_cfg.get("residual_band_hz", (20.0, 0.45)))
    res_nperseg = int(noise_cfg.get("residual_nperseg", 1024))
    candidates = list(candidates)

    # 1. Initial noise model from the raw gap (inflated by broadband gaps; weights only).
    target_train = np.where(np.isfinite(train.target), train.target, 0.0)
    noise = estimate_noise(target_train, train.segments, fs, band, corner, nperseg, "raw gap")
    train.prepare(noise)
    cache: dict = {}
    single_nl: dict[str, dict[str, float]] = {}
    for c in candidates:
        single_nl[c.name] = search_nonlinear(c, None, [], train, cache)

    # 2. Noise model from the residual of the whole library fitted to the training part.
    full = _Model(candidates, [single_nl[c.name] for c in candidates])
    residual_raw = _library_residual(full, train, cache)
    # With the library's gaps removed, the band can reach down to where the white force
    # noise dominates (its share at 250 Hz is a few % of the sensor part: badly determined).
    noise = estimate_noise(
        residual_raw,
        train.segments,
        fs,
        res_band,
        corner,
        res_nperseg,
        "training residual of the library",
    )

    # 3. Re-whiten with the final noise model; single fits and ranking.
    cache.clear()
    train.prepare(noise)
    heldout.prepare(noise)
    assert train.y is not None and heldout.y is not None
    fit_t, fit_h = LinearFit(train), LinearFit(heldout)
    for c in candidates:
        single_nl[c.name] = search_nonlinear(c, single_nl[c.name], [], train, cache, local=True)
    # The held-out part's own noise floor, from the residual of the whole library fitted
    # to it (a nuisance: 2 numbers per axis). The held-out energies are then compared with
    # the floor of the same noise realisation, which removes most of its +-sqrt(2/n)
    # energy fluctuation from the excess (it matters for noise-like gaps).
    full = _Model(candidates, [single_nl[c.name] for c in candidates])
    heldout.floor = estimate_noise(
        _library_residual(full, heldout, cache),
        heldout.segments,
        fs,
        res_band,
        corner,
        res_nperseg,
        "held-out residual of the library",
    )
    stats_h = part_stats(heldout.y, heldout)
    stats_t = part_stats(train.y, train)
    present_h = stats_h.present(z_crit, excess_min)
    present_t = stats_t.present(z_crit, excess_min)
    ss_h = float(stats_h.ss.sum())
    n_h = float(stats_h.noise.sum())
    ss_t = float(np.sum(train.y**2))

    rows: list[dict[str, Any]] = []
    for c in candidates:
        nl = single_nl[c.name]
        model = _Model([c], [nl])
        bt = model.blocks(train, cache)
        bh = model.blocks(heldout, cache)
        th, ssr_t = fit_t.solve(bt)
        pred_h = predict_blocks(bh, th, heldout.n)
        ssr_h_axes = np.sum((heldout.y - pred_h) ** 2, axis=0)
        gain = ss_h - float(ssr_h_axes.sum())
        var = _noise_product_var(pred_h, heldout)
        z = gain / (2.0 * math.sqrt(var)) if var > 0 else (math.inf if gain > 0 else 0.0)
        rows.append(
            {
                "c": c,
                "nl": nl,
                "th": th,
                "ssr_t": ssr_t,
                "gain": gain,
                "z": z,
                "gain_axes": stats_h.ss - ssr_h_axes,
                "active": np.any(pred_h != 0, axis=0),
            }
        )
    # The held-out gap above the floor: the excess energy, but at least what the best
    # candidate removes (below the omnibus detection limit the excess estimate is noisier
    # than a good candidate's gain).
    best_gain = max((r["gain"] for r in rows if r["z"] > z_crit), default=0.0)
    sigma_h = float(np.sqrt(np.sum(stats_h.noise_std**2)))
    gap_energy = max(ss_h - n_h, best_gain, z_crit * sigma_h, 1e-300)
    gap_axes = np.maximum(stats_h.excess(), 0.0)
    ranking: list[RankRow] = []
    for r in rows:
        c = r["c"]
        per_axis = {}
        for i, a in enumerate(AXES):
            if r["active"][i]:
                den = max(gap_axes[i], r["gain_axes"][i], z_crit * stats_h.noise_std[i], 1e-300)
                per_axis[a] = _pct(r["gain_axes"][i], den)
        ranking.append(
            RankRow(
                effect=c.name,
                kind=c.kind,
                explained_heldout_pct=_pct(r["gain"], gap_energy),
                explained_heldout_total_pct=_pct(r["gain"], ss_h),
                explained_train_pct=_pct(ss_t - r["ssr_t"], ss_t),
                z_score=float(r["z"]),
                significant=bool(r["z"] > z_crit),
                params=c.parameters(r["th"], r["nl"]),
                per_axis_explained_pct=per_axis,
            )
        )
    ranking.sort(key=lambda r: r.explained_heldout_pct, reverse=True)

    # 4. Greedy forward selection on held-out improvement.
    selected: list[Candidate] = []
    sel_nl: list[dict[str, float]] = []
    steps: list[dict[str, Any]] = []
    current_pred = np.zeros_like(heldout.y)
    current_ssr = ss_h
    alone_ok = {r["c"].name: bool(r["z"] > z_crit and r["gain"] > 0) for r in rows}
    # No omnibus "is anything left" test here: a candidate's own z-test is far more
    # powerful than the excess-energy test, and it guards against chance fits itself.
    while len(selected) < max_effects:
        best = None
        for c in candidates:
            # (3) a candidate must also explain held-out gap on its own: one that only
            # mops up the misfit of an imperfectly modelled effect (negative alone) is not
            # a second effect.
            if c in selected or not alone_ok[c.name]:
                continue
            model = _Model(selected + [c], sel_nl + [single_nl[c.name]])
            th, _ = fit_t.solve(model.blocks(train, cache))
            ssr = fit_h.evaluate(model.blocks(heldout, cache), th)
            if best is None or ssr < best[1]:
                best = (c, ssr, th, model)
        if best is None:
            break
        c, ssr, th, model = best
        pred = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
        gain = current_ssr - ssr
        var = _noise_product_var(pred - current_pred, heldout)
        z = gain / (2.0 * math.sqrt(var)) if var > 0 else (math.inf if gain > 0 else 0.0)
        # What is left above the floor cannot be known better than z sigma_E: a step must
        # explain a share of at least that (a remainder "at the floor" is not free).
        left = max(current_ssr - n_h, z_crit * sigma_h)
        step = {
            "candidate": c.name,
            "heldout_gain": gain,
            "z_score": float(z),
            "fraction_of_remaining": gain / left if left > 0 else math.inf,
        }
        if not (z > z_crit and gain >= min_step * left and gain > 0):
            step["accepted"] = False
            steps.append(step)
            break
        step["accepted"] = True
        steps.append(step)
        selected.append(c)
        sel_nl.append(single_nl[c.name])
        current_pred, current_ssr = pred, ssr

    # 5. Joint refinement of the nonlinear parameters of the selected set, then final fit.
    if len(selected) > 1:
        for i, c in enumerate(selected):
            if not c.nonlinear_bounds():
                continue
            others = _Model(
                [s for j, s in enumerate(selected) if j != i],
                [n for j, n in enumerate(sel_nl) if j != i],
            ).blocks(train, cache)
            sel_nl[i] = search_nonlinear(c, sel_nl[i], others, train, cache, local=True)
    fitted_list: list[FittedCandidate] = []
    final_res = heldout.y.copy()
    if selected:
        model = _Model(selected, sel_nl)
        bt = model.blocks(train, cache)
        th, _ = fit_t.solve(bt)
        th_std = fit_t.standard_errors(bt, th, int(round(0.5 * fs)))
        for c, nl, t, t_std in zip(selected, sel_nl, _split(th, bt), _split(th_std, bt)):
            fitted_list.append(FittedCandidate(c, np.asarray(t), dict(nl), np.asarray(t_std)))
        final_res = heldout.y - predict_blocks(model.blocks(heldout, cache), th, heldout.n)
        current_ssr = float(np.sum(final_res**2))

    gap_energy = max(gap_energy, ss_h - current_ssr)
    explained = (ss_h - current_ssr) / gap_energy
    gap_present = bool(present_h.any() or present_t.any())
    partial: list[FittedCandidate] = []
    if not fitted_list:
        if gap_present:
            top, decision = "unexplained", "a gap above the noise floor that no candidate explains"
        else:
            top, decision = "none", "no gap above the noise floor"
    elif present_h.any() and explained < min_explained:
        partial, fitted_list = fitted_list, []
        top = "unexplained"
        decision = (
            f"the significant candidates explain only {100 * explained:.0f} % of the held-out "
            f"gap above the noise floor (< {100 * min_explained:.0f} %)"
        )
    else:
        top = fitted_list[0].name
        decision = f"{', '.join(f.name for f in fitted_list)} explain {100 * explained:.0f} % of the held-out gap"
    return Attribution(
        top_effect=top,
        selected=fitted_list,
        partial=partial,
        ranking=ranking,
        steps=steps,
        noise=noise,
        heldout_noise=heldout.noise_floor,
        heldout_stats=stats_h,
        train_stats=stats_t,
        gap_present_axes=[a for a, p, q in zip(AXES, present_h, present_t) if p or q],
        explained_pct=float(100.0 * explained),
        decision=decision,
        final_heldout_residual=final_res,
        heldout_gap_energy=float(gap_energy),
        heldout_selected_gain=float(ss_h - current_ssr),
        settings={
            "z_critical": z_crit,
            "min_step_fraction": min_step,
            "min_explained": min_explained,
            "gap_excess_min": excess_min,
            "max_effects": max_effects,
            "noise_band_hz": list(noise.band_hz),
            "weight_corner_hz": corner,
        },
    )
