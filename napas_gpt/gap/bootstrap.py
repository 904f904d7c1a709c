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
  ranking blocks, from block-wise Gram products (``G = sum_b c_b G_b``; every column, the
  fixed parts included, free, and the noise of a held-out gain taken as white with the
  largest per-axis whitened variance: an approximation of the full rule, stated in the
  report), and each named effect's share of resamples that select it is reported;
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
from napas_gpt.gap.terms import Candidate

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
    """Block-wise Gram products of every candidate's columns on one part (all free)."""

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
        self.g = np.zeros((resampler.n_blocks, k, k))
        self.r = np.zeros((resampler.n_blocks, k))
        self.yy = resampler.block_sums(np.sum(part.y**2, axis=1))
        for a in range(6):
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
                self.g[i] += rows.T @ rows
                self.r[i] += rows.T @ part.y[edges[i] : edges[i + 1], a]

    def weighted(self, c: NDArray[np.int64]) -> tuple[FloatArray, FloatArray, float]:
        return (
            np.tensordot(c, self.g, axes=1),
            c @ self.r,
            float(c @ self.yy),
        )


def _solve(g: FloatArray, r: FloatArray, idx: list[int]) -> FloatArray:
    theta = np.zeros(len(r))
    if idx:
        sub = g[np.ix_(idx, idx)]
        d = np.sqrt(np.maximum(np.diag(sub), 1e-300))
        th, *_ = np.linalg.lstsq(sub / np.outer(d, d), r[idx] / d, rcond=1e-12)
        theta[idx] = th / d
    return theta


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
    noise_var: float,
    block_s: float,
    n_resamples: int,
    seed: int,
) -> dict[str, float]:
    """Share of block-bootstrap resamples in which the forward selection picks each
    candidate (module docstring; ``noise_var``: the whitened noise variance per row)."""
    model = CandidateSet(list(candidates), [single_nl[c.name] for c in candidates])
    rs_t, rs_h = BlockResampler.of(train, block_s), BlockResampler.of(heldout, block_s)
    gt = _BlockGram(model.blocks(train, cache), train, rs_t)
    gh = _BlockGram(model.blocks(heldout, cache), heldout, rs_h)
    rng = np.random.default_rng(seed)
    counts = {c.name: 0 for c in candidates}
    for _ in range(int(n_resamples)):
        g_t, r_t, _ = gt.weighted(rs_t.counts(rng))
        g_h, r_h, yy_h = gh.weighted(rs_h.counts(rng))
        n_h = noise_var * float(rs_h.n_rows)
        chosen: list[int] = []
        current = np.zeros(gt.p)
        current_ssr = yy_h
        while len(chosen) < max_effects:
            best = None
            for i, c in enumerate(candidates):
                if i in chosen or not alone_ok.get(c.name, False):
                    continue
                idx = [j for k in chosen + [i] for j in gt.index[k]]
                theta = _solve(g_t, r_t, idx)
                ssr = yy_h - 2.0 * theta @ r_h + theta @ g_h @ theta
                if best is None or ssr < best[1]:
                    best = (i, ssr, theta)
            if best is None:
                break
            i, ssr, theta = best
            gain = current_ssr - ssr
            delta = theta - current
            var = noise_var * float(delta @ g_h @ delta)
            z = gain / (2.0 * math.sqrt(var)) if var > 0 else 0.0
            left = max(current_ssr - n_h, z_critical * math.sqrt(2.0 * rs_h.n_rows) * noise_var)
            if not (z > z_critical and gain > 0 and gain >= min_step_fraction * left):
                break
            chosen.append(i)
            current, current_ssr = theta, ssr
        for i in chosen:
            counts[candidates[i].name] += 1
    return {name: k / max(int(n_resamples), 1) for name, k in counts.items()}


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
