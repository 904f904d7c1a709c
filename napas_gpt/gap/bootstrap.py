r"""Uncertainty and identifiability: block-bootstrap intervals, selection frequency, confusion.

The gap's samples are strongly correlated (a 2 kHz log of motions that last seconds), so
resampling single samples would understate every spread. The moving-block bootstrap
resamples whole blocks of ``block_s`` seconds (default 0.5 s, longer than the loop's and
the whitening's memory) with replacement, ``n_resamples`` times, seeded:

* **explained / shrink intervals** on the test part: for each resample the per-axis
  energies ``SS_a`` (gap), ``SSR_a`` (after the terms) and the noise part ``N_a`` (the
  floor, scaled by the resampled row count) give ``explained = (SS - SSR) / E`` and
  ``shrink = 100 (1 - sqrt(max(SS_after - N, 0) / E))`` with ``E`` as in the point
  estimate; the interval is the 5-95 % percentile range (90 %);
* **selection frequency**: the forward selection is rerun on resampled training and
  ranking blocks, from block-wise per-axis Gram products (``G_a = sum_b c_b G_ba``; every
  column, the fixed parts included, free, and the noise of a held-out gain taken as white
  with each axis' whitened variance), with the step rules, the axis rule and the sign
  constraints of the forward selection (not its nuisance block or two-way rule: an
  approximation, stated in the report), and each named effect's share of resamples that
  select it is reported;
* **confusion pairs**: the correlation of the whitened held-out signatures (each
  candidate fitted alone) of the selected effects and the runners-up; a pair above
  ``CONFUSED`` cannot be told apart by these logs, whichever was chosen.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.gap.fit import Block, CandidateSet, LinearFit, PartData, predict_blocks
from napas_gpt.gap.terms import GENERIC_KIND, Candidate

__all__ = [
    "CONFUSED",
    "BlockResampler",
    "confusion_pairs",
    "energy_interval",
    "selection_frequency",
]

#: |correlation| of two whitened signatures above which they are flagged as confounded.
CONFUSED = 0.9
#: Percentiles of the reported interval (90 %).
PERCENTILES = (5.0, 95.0)


@dataclass
class BlockResampler:
    """Block multiplicities for the rows of a part (its ``kept`` sample ranges)."""

    starts: NDArray[np.int64]
    n_rows: int

    @classmethod
    def of(cls, part: PartData, block_s: float) -> BlockResampler:
        length = max(int(round(block_s * part.signals.fs)), 1)
        starts, row = [], 0
        for a, b in part.kept:
            starts.extend(range(row, row + (b - a), length))
            row += b - a
        return cls(np.asarray(starts, dtype=np.int64), row)

    @property
    def n_blocks(self) -> int:
        return len(self.starts)

    def counts(self, rng: np.random.Generator) -> NDArray[np.int64]:
        """How often each block is drawn (sums to the number of blocks)."""
        draw = rng.integers(0, self.n_blocks, self.n_blocks)
        return np.bincount(draw, minlength=self.n_blocks)

    def block_sums(self, x: FloatArray) -> FloatArray:
        """Per-block sums of the rows of ``x`` (n, ...) -> (n_blocks, ...)."""
        return np.add.reduceat(x, self.starts, axis=0)

    def block_rows(self) -> NDArray[np.int64]:
        return np.diff(np.append(self.starts, self.n_rows))


def _percentiles(values: Sequence[float]) -> list[float]:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return [math.nan, math.nan]
    return [float(p) for p in np.percentile(v, PERCENTILES)]


def energy_interval(
    resampler: BlockResampler,
    before: FloatArray,
    after: FloatArray,
    noise_per_row: FloatArray,
    noise_std_per_row: FloatArray,
    axes: Sequence[int],
    z_critical: float,
    n_resamples: int,
    seed: int,
) -> dict[str, Any]:
    """90 % intervals of the explained share and the shrink of ``axes`` (pooled) and of
    each axis (module docstring). ``before``/``after``: whitened test rows (n, 6);
    ``noise_per_row``/``noise_std_per_row``: the floor's energy and its std per row (6,)."""
    rng = np.random.default_rng(seed)
    sb = resampler.block_sums(before**2)
    sa = resampler.block_sums(after**2)
    rows = resampler.block_rows()
    axes = list(axes)
    pooled_e, pooled_s, per_axis = [], [], {a: [] for a in axes}
    for _ in range(int(n_resamples)):
        c = resampler.counts(rng)
        ss, ssr, n = c @ sb, c @ sa, float(c @ rows)
        noise = noise_per_row * n
        sigma = noise_std_per_row * math.sqrt(n)
        gain = ss - ssr
        energy = np.maximum.reduce([ss - noise, gain, z_critical * sigma, np.full(6, 1e-300)])
        for a in axes:
            per_axis[a].append(100.0 * gain[a] / energy[a])
        if axes:
            e = float(energy[axes].sum())
            pooled_e.append(100.0 * float(gain[axes].sum()) / e)
            left = max(float((ssr - noise)[axes].sum()), 0.0)
            pooled_s.append(100.0 * (1.0 - math.sqrt(min(left / e, 1e6))))
    return {
        "explained_ci": _percentiles(pooled_e),
        "shrink_ci": _percentiles(pooled_s),
        "per_axis_explained_ci": {a: _percentiles(v) for a, v in per_axis.items()},
    }


class _BlockGram:
    """Block-wise, per-axis Gram products of every candidate's columns on one part (all
    free): ``g[b, a] = X_ba^T X_ba``, ``r[b, a] = X_ba^T y_ba``, ``yy[b, a] = y_ba^T y_ba``
    for block ``b`` and axis ``a``, so that a candidate can be restricted to some axes."""

    def __init__(self, blocks: Sequence[Block], part: PartData, resampler: BlockResampler) -> None:
        assert part.y is not None
        # Parameter index of each candidate: its free columns, then one for a fixed part.
        self.index: list[list[int]] = []
        k = 0
        for b in blocks:
            width = b.p + (1 if b.offset else 0)
            self.index.append(list(range(k, k + width)))
            k += width
        self.p = k
        edges = np.append(resampler.starts, resampler.n_rows)
        n_axes = part.y.shape[1]
        self.g = np.zeros((resampler.n_blocks, n_axes, k, k))
        self.r = np.zeros((resampler.n_blocks, n_axes, k))
        self.yy = resampler.block_sums(part.y**2)
        for a in range(n_axes):
            x = np.zeros((part.n, k))
            used = False
            for b, idx in zip(blocks, self.index):
                if a in b.free:
                    x[:, idx[: b.p]] = b.free[a]
                    used = True
                if b.offset and a in b.offset:
                    x[:, idx[-1]] = b.offset[a]
                    used = True
            if not used:
                continue
            for i in range(resampler.n_blocks):
                rows = x[edges[i] : edges[i + 1]]
                self.g[i, a] = rows.T @ rows
                self.r[i, a] = rows.T @ part.y[edges[i] : edges[i + 1], a]

    def weighted(self, c: NDArray[np.int64]) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per-axis ``G`` (6, k, k), ``r`` (6, k) and ``y^T y`` (6,) of the resample ``c``."""
        return np.tensordot(c, self.g, axes=1), np.tensordot(c, self.r, axes=1), c @ self.yy


def _solve(g: FloatArray, r: FloatArray, idx: list[int]) -> FloatArray:
    theta = np.zeros(len(r))
    if idx:
        sub = g[np.ix_(idx, idx)]
        d = np.sqrt(np.maximum(np.diag(sub), 1e-300))
        th, *_ = np.linalg.lstsq(sub / np.outer(d, d), r[idx] / d, rcond=1e-12)
        theta[idx] = th / d
    return theta


#: A term of the bootstrap's selection: candidate index and the axes its columns act on.
_Term = tuple[int, tuple[int, ...]]


def _axis_masks(
    terms: Sequence[_Term], index: Sequence[Sequence[int]], p: int, n_axes: int
) -> FloatArray:
    """(n_axes, p) 0/1 masks of the columns each axis' model uses."""
    mask = np.zeros((n_axes, p))
    for i, axes in terms:
        for a in axes:
            mask[a, index[i]] = 1.0
    return mask


def _fit_terms(
    g: FloatArray, r: FloatArray, mask: FloatArray, nonnegative: NDArray[np.bool_]
) -> FloatArray:
    """Least squares of the masked per-axis model on ``(g, r)``; per-axis coefficients
    (n_axes, p) (a term restricted to some axes has zero coefficients on the others).

    A ``nonnegative`` column that fits negative is held at 0 and the rest refitted (the
    active set of :func:`napas_gpt.gap.forward.physical_fit`)."""
    mask = mask.copy()
    while True:
        gm = np.einsum("ai,aij,aj->ij", mask, g, mask)
        rm = np.einsum("ai,ai->i", mask, r)
        idx = [int(j) for j in np.flatnonzero(mask.any(axis=0))]
        theta = _solve(gm, rm, idx)
        negative = nonnegative & (theta < 0.0)
        if not negative.any():
            return mask * theta[None, :]
        mask[:, negative] = 0.0


def _axis_ssr(g: FloatArray, r: FloatArray, yy: FloatArray, theta: FloatArray) -> FloatArray:
    """Per-axis residual energy ``y'y - 2 theta_a' r_a + theta_a' G_a theta_a`` (n_axes,)."""
    return yy - 2.0 * np.einsum("ai,ai->a", theta, r) + np.einsum("ai,aij,aj->a", theta, g, theta)


def _quadratic(g: FloatArray, d: FloatArray) -> FloatArray:
    """Per-axis ``d_a^T G_a d_a`` (n_axes,): the energy of a prediction change ``d``; times
    the whitened noise variance, the variance of its product with the noise."""
    return np.einsum("ai,aij,aj->a", d, g, d)


def selection_frequency(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    alone_ok: dict[str, bool],
    train: PartData,
    heldout: PartData,
    cache: dict,
    *,
    z_critical: float,
    min_step_fraction: float,
    max_effects: int,
    noise_var: float | FloatArray,
    block_s: float,
    n_resamples: int,
    seed: int,
) -> dict[str, float]:
    """Share of block-bootstrap resamples in which the forward selection picks each
    candidate (module docstring; ``noise_var``: the whitened noise variance per row, one
    value or one per axis).

    Each resample runs the forward selection's rules (1)-(3) with the axis rule: a named
    effect that fails the pooled step share but passes it, with its own z-test, on some
    axes enters on those axes only (:func:`napas_gpt.gap.forward.forward_select`), and a
    sign-constrained parameter that fits negative is held at 0. Not repeated here: the
    nuisance block and the two-way rule.
    """
    model = CandidateSet(list(candidates), [single_nl[c.name] for c in candidates])
    rs_t, rs_h = BlockResampler.of(train, block_s), BlockResampler.of(heldout, block_s)
    gt = _BlockGram(model.blocks(train, cache), train, rs_t)
    gh = _BlockGram(model.blocks(heldout, cache), heldout, rs_h)
    nonnegative = np.zeros(gt.p, dtype=bool)
    for c, idx in zip(candidates, gt.index):
        for j, n in zip(idx, c.basis_names(single_nl[c.name])):
            nonnegative[j] = n in c.nonnegative
    rules = _Rules(
        index=gt.index,
        named=[c.kind != GENERIC_KIND for c in candidates],
        allowed=[bool(alone_ok.get(c.name, False)) for c in candidates],
        nonnegative=nonnegative,
        z_critical=float(z_critical),
        min_step_fraction=float(min_step_fraction),
        max_effects=int(max_effects),
    )
    nv = np.broadcast_to(np.asarray(noise_var, dtype=np.float64), (gt.g.shape[1],))
    rng = np.random.default_rng(seed)
    counts = {c.name: 0 for c in candidates}
    for _ in range(int(n_resamples)):
        train_gram = gt.weighted(rs_t.counts(rng))[:2]
        c_h = rs_h.counts(rng)
        noise = nv * float(c_h @ rs_h.block_rows())
        for i, _axes in rules.select(train_gram, gh.weighted(c_h), noise, nv):
            counts[candidates[i].name] += 1
    return {name: k / max(int(n_resamples), 1) for name, k in counts.items()}


@dataclass(frozen=True)
class _Rules:
    """The forward selection's rules on Gram products (:func:`selection_frequency`)."""

    index: list[list[int]]
    named: list[bool]
    allowed: list[bool]
    nonnegative: NDArray[np.bool_]
    z_critical: float
    min_step_fraction: float
    max_effects: int

    def select(
        self,
        train: tuple[FloatArray, FloatArray],
        heldout: tuple[FloatArray, FloatArray, FloatArray],
        noise: FloatArray,
        noise_var: FloatArray,
    ) -> list[_Term]:
        """Greedy selection on one resample: ``train = (G_a, r_a)``, ``heldout = (G_a, r_a,
        y'y_a)``, ``noise`` the held-out noise energy per axis, ``noise_var`` per row."""
        g_h, r_h, yy_h = heldout
        n_axes, p = g_h.shape[0], g_h.shape[1]
        every = tuple(range(n_axes))
        zc = self.z_critical
        sigma = zc * math.sqrt(2.0 * float(np.sum(noise * noise_var)))
        terms: list[_Term] = []
        current, current_ssr = np.zeros((n_axes, p)), yy_h.copy()
        rejected: set[int] = set()

        def trial(term: _Term) -> tuple[FloatArray, FloatArray]:
            mask = _axis_masks(terms + [term], self.index, p, n_axes)
            theta = _fit_terms(*train, mask, self.nonnegative)
            return theta, _axis_ssr(g_h, r_h, yy_h, theta)

        while len(terms) < self.max_effects:
            chosen = {i for i, _ in terms} | rejected
            tries = [
                (i, *trial((i, every)))
                for i in range(len(self.index))
                if i not in chosen and self.allowed[i]
            ]
            if not tries:
                break
            i, theta, ssr = min(tries, key=lambda t: float(t[2].sum()))
            gain = current_ssr - ssr
            change_var = noise_var * _quadratic(g_h, theta - current)
            total = float(gain.sum())
            z = total / (2.0 * math.sqrt(float(change_var.sum()))) if change_var.sum() > 0 else 0.0
            left = max(float(np.sum(current_ssr - noise)), sigma)
            axes: tuple[int, ...] = every
            if not (z > zc and total > 0 and total >= self.min_step_fraction * left):
                # The axis rule whatever the pooled z and gain (napas_gpt.gap.selection).
                axes = (
                    _passing_axes(
                        gain, current_ssr - noise, noise, change_var, zc, self.min_step_fraction
                    )
                    if self.named[i]
                    else ()
                )
                if not axes:
                    rejected.add(i)
                    continue
                theta, ssr = trial((i, axes))
            terms.append((i, axes))
            current, current_ssr = theta, ssr
        return terms


def _passing_axes(
    gain: FloatArray,
    above_floor: FloatArray,
    noise: FloatArray,
    change_var: FloatArray,
    z_critical: float,
    min_step_fraction: float,
) -> tuple[int, ...]:
    """Axes where a step passes rules (1)-(2) alone (``napas_gpt.gap.forward._axis_step``):
    gain > 0, at least ``min_step_fraction`` of what is left above the floor there (no less
    than ``z sqrt(2 N_a)``), and its own z-test."""
    out = []
    for a in range(len(gain)):
        left = max(float(above_floor[a]), z_critical * math.sqrt(2.0 * max(float(noise[a]), 0.0)))
        if not (gain[a] > 0 and left > 0 and gain[a] >= min_step_fraction * left):
            continue
        if change_var[a] > 0 and gain[a] / (2.0 * math.sqrt(change_var[a])) > z_critical:
            out.append(a)
    return tuple(out)


def confusion_pairs(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    names: Sequence[str],
    train: PartData,
    heldout: PartData,
    cache: dict,
) -> dict[str, Any]:
    """Correlation matrix of the whitened held-out signatures of ``names`` (each fitted
    alone on ``train``) and the pairs above :data:`CONFUSED`."""
    by_name = {c.name: c for c in candidates}
    names = [n for n in names if n in by_name]
    fit_t = LinearFit(train)
    sig = []
    for n in names:
        model = CandidateSet([by_name[n]], [single_nl[n]])
        theta, _ = fit_t.solve(model.blocks(train, cache))
        sig.append(predict_blocks(model.blocks(heldout, cache), theta, heldout.n).ravel())
    k = len(names)
    corr = np.eye(k)
    for i in range(k):
        for j in range(i + 1, k):
            den = float(np.linalg.norm(sig[i]) * np.linalg.norm(sig[j]))
            corr[i, j] = corr[j, i] = float(sig[i] @ sig[j]) / den if den > 0 else 0.0
    pairs = [
        {"a": names[i], "b": names[j], "correlation": float(corr[i, j])}
        for i in range(k)
        for j in range(i + 1, k)
        if abs(corr[i, j]) > CONFUSED
    ]
    return {"names": list(names), "correlation": corr.tolist(), "confused": pairs}
