r"""Fits of candidates to the whitened gap of a part (training or held-out data).

A candidate's basis (:mod:`napas_gpt.gap.terms`) is mapped to the equivalent-force domain
(:func:`napas_gpt.gap.equivalent_force.to_gap_domain`) and whitened per axis
(:class:`napas_gpt.gap.noise.Whitener`) into a :class:`Block`; :class:`LinearFit` solves
joint least squares of blocks from cached Gram products, :func:`search_nonlinear` finds
the nonlinear parameters by bounded 1-D searches, and :func:`part_stats` /
:func:`noise_product_var` give the energies and noise variances the significance rule
(:mod:`napas_gpt.gap.selection`) compares.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.data.signals import runs_to_mask
from napas_gpt.errors import NapasError
from napas_gpt.gap.equivalent_force import force_to_gap_domain, to_gap_domain
from napas_gpt.gap.noise import NoiseModel, Whitener
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.terms import Candidate

__all__ = [
    "Block",
    "CandidateSet",
    "LinearFit",
    "PartData",
    "PartStats",
    "candidate_block",
    "library_residual",
    "noise_product_var",
    "nonlinear_on_bound",
    "part_stats",
    "predict_blocks",
    "search_nonlinear",
    "split_theta",
]


_BLOCK_SERIALS = itertools.count()


@dataclass
class Block:
    """A candidate's whitened signature on one part, stored per active axis.

    ``free[a]`` is (n, p) for each axis ``a`` where any column is non-zero; ``offset[a]``
    (n,) the fixed (gain-1) part; ``p`` the number of free columns.
    """

    free: dict[int, FloatArray]
    offset: dict[int, FloatArray]
    p: int
    # The key of this block's Gram products in its part's cache. A serial number, not
    # ``id()``: the id of a freed block is reused by the next one, whose products would
    # then be read from the stale entries.
    serial: int = field(default_factory=lambda: next(_BLOCK_SERIALS), compare=False, repr=False)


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
    #: Per axis, an orthonormal (n, r) basis every block is projected off (the per-log
    #: map of :mod:`napas_gpt.gap.local_map`); None: no projection.
    projector: dict[int, FloatArray] | None = None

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
                mapped = _gap_domain_zero_head(cols, enters, masses[a], ts)
                free[a] = self.whitener.axis(mapped, a)
            if offset is not None and np.any(offset[:, a] != 0.0):
                mapped = _gap_domain_zero_head(offset[:, a : a + 1], enters, masses[a], ts)
                off[a] = np.ascontiguousarray(self.whitener.axis(mapped, a)[:, 0])
        for a, q in (self.projector or {}).items():
            if a in free:
                free[a] = np.ascontiguousarray(free[a] - q @ (q.T @ free[a]))
            if a in off:
                off[a] = np.ascontiguousarray(off[a] - q @ (q.T @ off[a]))
        return Block(free, off, p)


def _gap_domain_zero_head(x: FloatArray, enters: str, mass: float, ts: float) -> FloatArray:
    """One axis' columns (T, k) through A (force) or m D2 (measurement); NaN head -> 0."""
    out = to_gap_domain(x, enters, mass, ts)
    out[:2] = 0.0
    return out


def candidate_block(cand: Candidate, nonlinear: Mapping[str, float], part: PartData) -> Block:
    """``cand``'s basis on ``part`` as a whitened :class:`Block` (checked: length, finite)."""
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
        if "ycols" not in self.cache:
            # Contiguous per-axis columns: a strided column dot is ~1000x slower. "ycols" is
            # written last: it marks both as there for a fit on another search thread.
            ycols = [np.ascontiguousarray(self.y[:, a]) for a in range(6)]
            self.cache["yy"] = float(np.sum(self.y**2))
            self.cache["ycols"] = ycols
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
        ids = [b.serial for b in blocks]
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


def split_theta(theta: FloatArray, blocks: Sequence[Block]) -> list[FloatArray]:
    """Stacked parameters ``theta`` cut into one vector per block."""
    out, i = [], 0
    for b in blocks:
        out.append(theta[i : i + b.p])
        i += b.p
    return out


# --------------------------------------------------------------------------------------
# Nonlinear parameters
# --------------------------------------------------------------------------------------


@dataclass
class CandidateSet:
    """Candidates with fixed nonlinear parameters; their blocks on a part, cached by
    ``(part, candidate, nonlinear)``."""

    candidates: list[Candidate]
    nonlinear: list[dict[str, float]]

    def blocks(self, part: PartData, cache: dict) -> list[Block]:
        out = []
        for c, nl in zip(self.candidates, self.nonlinear):
            key = (part.name, c.cache_key, tuple(sorted(nl.items())))
            if key not in cache:
                cache[key] = candidate_block(c, nl, part)
            out.append(cache[key])
        return out


#: A nonlinear parameter within this share of its search range of a bound is "on the bound".
BOUND_TOLERANCE = 0.01


def nonlinear_on_bound(cand: Candidate, nonlinear: Mapping[str, float]) -> list[str]:
    """Names of ``cand``'s searched nonlinear parameters that ended on a search bound.

    The least-squares optimum then lies at or beyond the edge of the range: the value is
    the search's, not the data's (a pitch "found" at the upper end of ``pitch_range`` is
    a smooth residual the periodic basis bends to fit), so it must be flagged, never
    reported as a finding.
    """
    out = []
    for name, (lo, hi) in cand.nonlinear_bounds().items():
        value = float(nonlinear.get(name, 0.5 * (lo + hi)))
        if min(value - lo, hi - value) <= BOUND_TOLERANCE * (hi - lo):
            out.append(name)
    return out


def _train_ssr(blocks: list[Block], train: PartData) -> float:
    return LinearFit(train).solve(blocks)[1]


SEARCH_THREADS = 2
"""Threads that evaluate the points of a coarse nonlinear grid. Each point is a basis on the
whole training part, whitened (numpy and scipy's filters, which release the GIL): on a
long log this is most of the diagnosis. The points are independent, so the result does
not depend on the number of threads."""


def _grid_values(objective: Any, grid: FloatArray) -> list[float]:
    """``[objective(g) for g in grid]``, on :data:`SEARCH_THREADS` threads."""
    if SEARCH_THREADS <= 1 or len(grid) < 2:
        return [objective(g) for g in grid]
    with ThreadPoolExecutor(max_workers=min(SEARCH_THREADS, len(grid))) as pool:
        return list(pool.map(objective, grid))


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
    grid_keys: set[tuple] = set()
    for name, (lo, hi) in bounds.items():

        def key_of(value: float, name: str = name) -> tuple:
            trial = dict(nl)
            trial[name] = float(value)
            return (train.name, cand.cache_key, tuple(sorted(trial.items())))

        def objective(value: float, name: str = name) -> float:
            key = key_of(value, name)
            trial = dict(key[2])
            if key not in cache:
                cache[key] = candidate_block(cand, trial, train)
            return _train_ssr(others + [cache[key]], train)

        if local:
            grid = cand.nonlinear_grid(name)
            step = float(np.median(np.diff(grid))) if len(grid) > 1 else (hi - lo) / 10
            a, b = max(lo, nl[name] - 2 * step), min(hi, nl[name] + 2 * step)
        else:
            grid = np.asarray(cand.nonlinear_grid(name), dtype=np.float64)
            values = _grid_values(objective, grid)
            grid_keys.update(key_of(g) for g in grid)
            i = int(np.argmin(values))
            a, b = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
            nl[name] = float(grid[i])
        if b > a:
            res = scipy.optimize.minimize_scalar(
                objective, bounds=(a, b), method="bounded", options={"xatol": (b - a) * 1e-4}
            )
            if res.fun <= objective(nl[name]):
                nl[name] = float(res.x)
    # Drop cached trial blocks of the training part for this candidate except the winner
    # and, within GRID_CACHE_BYTES, the coarse grid's points (a later search of the same
    # candidate on this part, with other terms beside it, evaluates the same grid): the
    # cache (and the Gram products keyed by block serial) would otherwise grow by every trial.
    keep = {(train.name, cand.cache_key, tuple(sorted(nl.items())))}
    keep |= _keep_grid(grid_keys, train, cache)
    mine = [k for k in cache if k[0] == train.name and k[1] == cand.cache_key and k not in keep]
    dropped = {cache[k].serial for k in mine}
    for key in mine:
        del cache[key]
    if dropped:
        for key in [k for k in train._gram if isinstance(k, tuple) and (set(k[1:]) & dropped)]:
            del train._gram[key]
    return nl


GRID_CACHE_BYTES = 3e9
"""Memory the coarse grids' whitened blocks may keep between searches [bytes]: the blocks
do not depend on the terms fitted beside them, so a re-search reuses them (on a long log
the grids are most of the diagnosis); beyond it, they are recomputed as before."""
# In ``cache``: the running total of the kept grid blocks [bytes] and their keys.
_GRID_BYTES = ("__grid_bytes__", "", ())
_KEPT = ("__grid_kept__", "", ())


def _block_bytes(block: Block) -> int:
    return sum(a.nbytes for a in block.free.values()) + sum(a.nbytes for a in block.offset.values())


def _keep_grid(grid_keys: set[tuple], train: PartData, cache: dict) -> set[tuple]:
    """The coarse grid's cache keys to keep after a search: those kept before, and the new
    ones while the kept total stays within :data:`GRID_CACHE_BYTES`."""
    new = {k for k in grid_keys if k in cache and k not in cache.get(_KEPT, set())}
    size = sum(_block_bytes(cache[k]) for k in new)
    kept = cache.setdefault(_KEPT, set())
    if cache.get(_GRID_BYTES, 0) + size <= GRID_CACHE_BYTES:
        cache[_GRID_BYTES] = cache.get(_GRID_BYTES, 0) + size
        kept |= new
    return kept & grid_keys


# --------------------------------------------------------------------------------------
# Residuals and noise statistics
# --------------------------------------------------------------------------------------


def _lower_per_axis(
    raw: FloatArray, residual: FloatArray, segments: Sequence[tuple[int, int]]
) -> FloatArray:
    """Per axis, the gap or its library residual, whichever has less energy.

    Both contain the noise; the library fit can also *add* to an axis (the delay term acts
    on all axes with one delay, fitted where the gap is), and the floor is then estimated
    from the raw gap of that axis.
    """
    mask = runs_to_mask(segments, len(raw))
    keep = np.sum(residual[mask] ** 2, axis=0) <= np.sum(raw[mask] ** 2, axis=0)
    return np.where(keep[None, :], residual, raw)


def library_residual(model: CandidateSet, part: PartData, cache: dict) -> FloatArray:
    """The part's gap minus the whole library fitted to it (force domain, lowered per axis)."""
    blocks = model.blocks(part, cache)
    theta, _ = LinearFit(part).solve(blocks)
    fitted = np.zeros_like(part.target)
    for c, nl, th in zip(model.candidates, model.nonlinear, split_theta(theta, blocks)):
        fitted += force_to_gap_domain(
            c.basis(part.signals, nl).evaluate(th), c.enters, part.signals.masses, part.signals.ts
        )
    target = np.where(np.isfinite(part.target), part.target, 0.0)
    return _lower_per_axis(
        target, target - np.where(np.isfinite(fitted), fitted, 0.0), part.segments
    )


def noise_product_var(p: FloatArray, part: PartData) -> float:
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
