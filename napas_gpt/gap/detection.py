r"""Detection limits: the smallest term each candidate could have shown in these logs.

For a candidate column :math:`\phi` (whitened, in the gap domain, on the test part) and a
true amplitude :math:`\theta`, the held-out gain of fitting it is
:math:`\theta^2 \|\phi\|^2` and the noise alone perturbs it with standard deviation
:math:`2 |\theta| \sqrt{var(\phi \cdot n)}`, so the selection statistic (rule (1) of
:mod:`napas_gpt.gap.selection`) is on average

.. math:: z(\theta) = \frac{|\theta| \, \|\phi\|^2}{2 \sqrt{var(\phi \cdot n)}} .

It crosses ``z_critical`` -- a 50 % chance of detection at the threshold -- at

.. math:: \theta_{min} = \frac{2 z_{crit} \sqrt{var(\phi \cdot n)}}{\|\phi\|^2},

reported in the parameter's unit and as the rms of the term it makes on the axis
(:math:`\theta_{min}` times the column's rms in the equivalent-force domain, N or N m).
The limit of a candidate on an axis is that of its most visible column. A candidate with
only a fixed part (the delay: a gain-1 offset for a delay :math:`\tau`) is scaled through
the offset ``o(tau)`` at its fitted value, first order in the parameter.

A candidate is *unobservable* on an axis where its signature is (numerically) zero once
it has passed through the loop and the whitening -- e.g. a constant sensor offset, which
the loop tracks away (:math:`m \ddot s = 0`) -- or where even a term
``UNOBSERVABLE_FACTOR`` times the axis' whole gap would stay below the limit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.signals import runs_to_mask
from napas_gpt.gap.equivalent_force import to_gap_domain
from napas_gpt.gap.fit import CandidateSet, PartData
from napas_gpt.gap.terms import Candidate

__all__ = ["UNOBSERVABLE_FACTOR", "axis_limits", "detection_limits"]

#: A term whose detection limit exceeds this many times the axis' gap rms is unobservable.
UNOBSERVABLE_FACTOR = 100.0
#: Whitened signature energy below this share of the raw one (per row) counts as zero.
_ZERO = 1e-20


def _rms(x: FloatArray, mask: NDArray[np.bool_]) -> float:
    v = x[mask]
    v = v[np.isfinite(v)]
    return float(math.sqrt(np.mean(v**2))) if v.size else 0.0


def _axis_noise_var(phi: FloatArray, axis: int, part: PartData, psd: dict) -> float:
    """``var(phi . n)`` of one axis' column: :func:`~napas_gpt.gap.fit.noise_product_var`
    with ``phi`` on ``axis`` and zeros elsewhere, computed on that column alone."""
    assert part.whitener is not None
    noise, weights = part.noise_floor, part.whitener.noise
    total, row = 0.0, 0
    for a, b in part.kept:
        seg = phi[row : row + (b - a)]
        row += b - a
        n_fft = 4 * len(seg)
        if n_fft not in psd:
            f = np.fft.rfftfreq(n_fft, d=1.0 / noise.fs)
            weight = np.full(len(f), 2.0)
            weight[0] = weight[-1] = 1.0
            psd[n_fft] = weight[:, None] * noise.whitened_psd(f, weights)
        spec = np.fft.rfft(seg, n=n_fft)
        total += float(np.sum(psd[n_fft][:, axis] * np.abs(spec) ** 2) * noise.fs / n_fft / 2.0)
    return total


def _limit(phi: FloatArray, axis: int, part: PartData, z_critical: float, psd: dict) -> float:
    """``theta_min`` of one whitened column on ``axis`` (inf if it has no signature)."""
    norm2 = float(phi @ phi)
    if not norm2 > _ZERO * len(phi):
        return math.inf
    var = _axis_noise_var(phi, axis, part, psd)
    return 2.0 * z_critical * math.sqrt(max(var, 0.0)) / norm2


def _reference_nonlinear(cand: Candidate, nl: dict[str, float]) -> dict[str, float]:
    """Nonlinear parameters to measure a fixed part at: the fitted ones, or a tenth into
    the search range where the fit sits at the low end (a delay fitted as 0 has no
    signature, but a small one has)."""
    out = dict(nl)
    for name, (lo, hi) in cand.nonlinear_bounds().items():
        if out.get(name, lo) <= lo + 0.01 * (hi - lo):
            out[name] = lo + 0.1 * (hi - lo)
    return out


def detection_limits(
    candidates: Sequence[Candidate],
    nonlinear: Mapping[str, Mapping[str, float]],
    part: PartData,
    z_critical: float,
) -> dict[str, dict[str, dict[str, Any]]]:
    """``candidate -> axis -> {force_rms_limit, params, observable}`` on ``part``.

    ``nonlinear``: each candidate's nonlinear parameters (its single fit); ``part``: a
    prepared part (whitened; the test part of the diagnosis).
    """
    signals = part.signals
    mask = runs_to_mask(part.segments, len(signals))
    gap_rms = [_rms(part.target[:, a], mask) for a in range(6)]
    cache: dict = {}
    psd: dict = {}
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for cand in candidates:
        nl = dict(nonlinear.get(cand.name, {}))
        if cand.nonlinear_bounds() and not cand.basis_names(nl):
            nl = _reference_nonlinear(cand, nl)
        block = CandidateSet([cand], [nl]).blocks(part, cache)[0]
        basis = cand.basis(signals, nl)
        names = basis.names
        entry: dict[str, dict[str, Any]] = {}
        for a in range(6):
            raw_cols = basis.columns[:, a, :]
            has_raw = bool(np.any(raw_cols[mask] != 0.0))
            has_offset = basis.offset is not None and bool(np.any(basis.offset[mask, a] != 0.0))
            if not (has_raw or has_offset):
                continue
            mapped = to_gap_domain(raw_cols, cand.enters, signals.masses[a], signals.ts)
            best, params = math.inf, {}
            for j, name in enumerate(names):
                if a not in block.free or not np.any(raw_cols[mask, j]):
                    continue
                theta = _limit(block.free[a][:, j], a, part, z_critical, psd)
                params[name] = theta
                best = min(best, theta * _rms(mapped[:, j], mask))
            if has_offset and a in block.offset:
                assert basis.offset is not None
                gain = _limit(block.offset[a], a, part, z_critical, psd)
                o = to_gap_domain(
                    basis.offset[:, a : a + 1], cand.enters, signals.masses[a], signals.ts
                )
                best = min(best, gain * _rms(o[:, 0], mask))
                params.update({k: gain * float(v) for k, v in nl.items()})
            observable = math.isfinite(best) and best <= UNOBSERVABLE_FACTOR * max(
                gap_rms[a], 1e-300
            )
            entry[AXIS_NAMES[a]] = {
                "force_rms_limit": float(best),
                "params": {k: float(v) for k, v in params.items()},
                "observable": bool(observable),
            }
        out[cand.name] = entry
    return out


def axis_limits(
    limits: Mapping[str, Mapping[str, Mapping[str, Any]]], named: Sequence[str]
) -> dict[str, float | None]:
    """Per axis, the largest observable limit of the ``named`` candidates: "no library
    effect above X on this axis" (None: no named candidate observable there). An entry
    marked ``confounded_with`` (absorbed by the per-log map and offset) has no limit on
    this log and is left out."""
    out: dict[str, float | None] = {}
    for axis in AXIS_NAMES:
        values = [
            limits[n][axis]["force_rms_limit"]
            for n in named
            if axis in limits.get(n, {})
            and limits[n][axis]["observable"]
            and "confounded_with" not in limits[n][axis]
        ]
        out[axis] = float(max(values)) if values else None
    return out
