r"""Stage 2 of the attribution: loop effects beyond the learned map's error along each log.

The learned static map's error along a path (the GP's residual, a function of the
coil-frame position) is on a real machine usually the largest z gap. Where the training
and held-out logs cover different regions of the stroke it does not transfer: no basis
fitted on one path predicts it on the other, so the generic ``static_map`` polynomial
(fitted on one part, scored on another) cannot remove it, and it then hides every smaller
z effect (a 1-2 % commutation crosstalk is a few % of it).

Here it is a *per-log nuisance*: on each part ``p`` a fine x-y basis ``N_p`` (tensor
cubic B-splines of knot spacing ``h`` over the stage range, the columns the part's path
touches, and the coil pose's deviations, since the map's error also changes with the
pose the air mounts give the coils: :func:`map_error_columns`) is fitted separately, and
the loop effects are judged on what is left (Frisch-Waugh-Lovell):

.. math::
    y_p \to P_p y_p, \quad \Phi_p \to P_p \Phi_p, \qquad
    P_p = I - Q_p Q_p^\top, \quad Q_p = \mathrm{orth}(W_p N_p)

with ``W_p`` the part's whitening. A term fitted on the projected training part is its
fit jointly with the training log's map error; its projected held-out residual is the
held-out residual with the held-out log's own map error refitted and the term fixed. The
selection rules of :mod:`napas_gpt.gap.selection` then apply unchanged, to the
remainder.

Why only loop effects: a force of the velocity, acceleration or command differs from any
function of position along a path that passes points at other speeds and in other
directions (and dwells), so it survives the projection; a static named effect is itself a
function of position, indistinguishable from a map error on one log, so it is judged
before (stage 1), by its transfer between the logs. Stage 2 runs on the remainder of
stage 1 (its accepted terms removed), only where that remainder still shows a gap on the
map's axis.

The map term's share is *in-sample* on each log (it is refitted there): reported as the
generic finding "learned static map error on z (fitted per log)", never as an effect.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.interpolate import BSpline

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.geometry import translator_in_coil_frame
from napas_gpt.gap.equivalent_force import force_to_gap_domain
from napas_gpt.gap.fit import (
    CandidateSet,
    PartData,
    candidate_block,
    predict_blocks,
)
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.terms import GENERIC_KIND, Candidate, FittedCandidate
from napas_gpt.gap.verdict import Contributions, contributions
from napas_gpt.sim.trajectory import DEFAULT_STAGE_RANGE

__all__ = [
    "LOCAL_MAP_NAME",
    "LocalMap",
    "beyond_local_map",
    "local_map_columns",
    "map_error_columns",
    "map_force_rms",
    "project_part",
    "surviving_share",
]

#: The name of the per-log map term in contributions, verdicts and findings.
LOCAL_MAP_NAME = "static_map_per_log"
#: The kinds of candidate searched beyond the map (functions of motion, not of position).
LOOP_KINDS = ("dynamic",)
#: A basis column whose whitened norm is below this share of the largest is not touched.
MIN_COLUMN_SHARE = 1e-3
#: A loop candidate whose columns keep less than this share of their whitened energy after
#: the projection (mean over its columns) is confounded with the per-log nuisance: a gain
#: error of the z command (m g plus a little) is an offset, and is not searched beyond it.
MIN_SURVIVING_SHARE = 0.25


def _spline_design(x: FloatArray, lo: float, hi: float, h: float) -> FloatArray:
    """Cubic B-spline design matrix (T, K) on uniform knots of spacing ``h`` over [lo, hi]."""
    n = max(int(math.ceil((hi - lo) / h)), 1)
    knots = lo + h * np.arange(-3, n + 4)
    xc = np.clip(x, lo, hi)
    return np.asarray(BSpline.design_matrix(xc, knots, 3, extrapolate=False).toarray())


def local_map_columns(signals: Signals, knot_spacing: float) -> FloatArray:
    """The tensor B-spline basis ``B_i(u) B_j(v)`` (T, K) of the coil-frame position [1].

    Only the columns the path touches are kept; the knots are fixed on the stage range, so
    the basis does not depend on the log's own range.
    """
    u, v = translator_in_coil_frame(signals.xy, signals.q_cm)
    (x0, x1), (y0, y1) = DEFAULT_STAGE_RANGE
    margin = 3.0 * knot_spacing
    bu = _spline_design(u, x0 - margin, x1 + margin, knot_spacing)
    bv = _spline_design(v, y0 - margin, y1 + margin, knot_spacing)
    iu = np.flatnonzero(bu.max(axis=0) > 0)
    iv = np.flatnonzero(bv.max(axis=0) > 0)
    cols = (bu[:, iu, None] * bv[:, None, iv]).reshape(len(u), -1)
    keep = np.abs(cols).sum(axis=0) > 0
    return cols[:, keep]


def map_error_columns(signals: Signals, knot_spacing: float) -> FloatArray:
    """The per-log basis of the learned map's error (T, K + 4): the coil-frame B-splines
    (:func:`local_map_columns`) and the coil/metrology pose's z, chi, psi, zeta deviations
    from their log means, each scaled to a peak of 1.

    The learned map has eight inputs: along one log its error changes with the coil pose
    too (the air mounts move it), to first order linearly in the small pose deviations.
    A pose that does not move gives a zero column, which the projection drops.
    """
    pose = signals.q_cm[:, 2:] - signals.q_cm[:, 2:].mean(axis=0)
    pose = pose / np.maximum(np.abs(pose).max(axis=0), 1e-300)
    return np.concatenate([local_map_columns(signals, knot_spacing), pose], axis=1)


def _orthonormal(m: FloatArray) -> FloatArray:
    """Orthonormal basis (n, r) of the column space of ``m`` (rank-revealing)."""
    norms = np.linalg.norm(m, axis=0)
    m = m[:, norms > MIN_COLUMN_SHARE * max(float(norms.max(initial=0.0)), 1e-300)]
    if m.shape[1] == 0:
        return m
    q, r = np.linalg.qr(m)
    d = np.abs(np.diag(r))
    return np.ascontiguousarray(q[:, d > 1e-8 * d.max()])


def _nuisance_matrix(
    part: PartData, axis: int, knot_spacing: float, generic: Sequence[Candidate], cache: dict
) -> FloatArray:
    """Whitened per-log nuisance columns of ``axis`` on ``part``: the map's B-splines, then
    the generic terms' columns on that axis."""
    cols = map_error_columns(part.signals, knot_spacing)
    entries = np.zeros((len(part.signals), 6, cols.shape[1]))
    entries[:, axis, :] = cols
    raw = part.block(entries, None, "force")
    blocks = [raw.free[axis]] if axis in raw.free else [np.zeros((part.n, 0))]
    for c in generic:
        key = (part.name, c.cache_key, ())
        if key not in cache:
            cache[key] = candidate_block(c, {}, part)
        free = cache[key].free.get(axis)
        if free is not None:
            blocks.append(free)
    return np.concatenate(blocks, axis=1)


def project_part(
    part: PartData,
    residual: FloatArray,
    axes: Sequence[int],
    knot_spacing: float,
    generic: Sequence[Candidate] = (),
    cache: dict | None = None,
) -> tuple[PartData, dict[int, FloatArray]]:
    """``part`` with its whitened rows projected off the per-log nuisance on ``axes``.

    The nuisance of an axis is the map's B-splines and the ``generic`` terms' columns (an
    offset or a drift is as much a property of one log as the map error along its path).
    ``residual`` (n, 6) becomes the new ``y``; every block computed on the returned part is
    projected too. Returns the part and the nuisance fit (whitened, per axis).
    """
    cache = {} if cache is None else cache
    q: dict[int, FloatArray] = {}
    fitted: dict[int, FloatArray] = {}
    for a in axes:
        m = _nuisance_matrix(part, a, knot_spacing, generic, cache)
        if m.shape[1] == 0:
            continue
        q[a] = _orthonormal(m)
        fitted[a] = q[a] @ (q[a].T @ residual[:, a])
    y = residual.copy()
    for a, f in fitted.items():
        y[:, a] -= f
    out = replace(part, name=f"{part.name}|beyond map", y=y, _gram={}, projector=q)
    return out, fitted


def map_force_rms(
    part: PartData, stage1: Sequence[FittedCandidate], axis: int, knot_spacing: float
) -> float:
    """rms [N] of the map's B-splines fitted (unwhitened least squares) to ``part``'s
    equivalent force less the stage-1 terms, along the part's samples, mean removed (a
    constant force is the offset's finding; the whitened fit cannot see a mean)."""
    sig = part.signals
    rows = np.concatenate([np.arange(i, j) for i, j in part.kept])
    if rows.size == 0:
        return 0.0
    r = np.where(np.isfinite(part.target[:, axis]), part.target[:, axis], 0.0)
    for f in stage1:
        term = f.candidate.basis(sig, f.nonlinear).evaluate(f.theta)
        r = (
            r
            - np.nan_to_num(force_to_gap_domain(term, f.candidate.enters, sig.masses, sig.ts))[
                :, axis
            ]
        )
    splines = map_error_columns(sig, knot_spacing)[rows]
    y = r[rows] - np.mean(r[rows])
    coef, *_ = np.linalg.lstsq(splines, y, rcond=1e-10)
    fit = splines @ coef
    return float(np.sqrt(np.mean((fit - fit.mean()) ** 2)))


@dataclass
class LocalMap:
    """Stage 2's outcome: the extra fitted effects, and the merged test contributions."""

    fitted: list[FittedCandidate]
    contributions: Contributions
    #: Per axis name: the map term's rms along the test log [N] and its column count.
    findings: dict[str, dict[str, Any]]
    steps: list[dict[str, Any]]
    test_residual: FloatArray


def surviving_share(
    cand: Candidate, nonlinear: dict[str, float], part: PartData, projected: PartData, cache: dict
) -> float:
    """Mean over ``cand``'s columns (and its fixed part) of the whitened energy left after
    the projection."""
    key = (part.name, cand.cache_key, tuple(sorted(nonlinear.items())))
    if key not in cache:
        cache[key] = candidate_block(cand, nonlinear, part)
    before = cache[key]
    after = CandidateSet([cand], [dict(nonlinear)]).blocks(projected, cache)[0]
    e0 = np.zeros(before.p + 1)
    e1 = np.zeros(before.p + 1)
    for a, m in before.free.items():
        e0[:-1] += np.sum(m**2, axis=0)
        e1[:-1] += np.sum(after.free[a] ** 2, axis=0)
    for a, v in before.offset.items():
        e0[-1] += float(v @ v)
        e1[-1] += float(after.offset[a] @ after.offset[a])
    used = e0 > 0
    return float(np.mean(e1[used] / e0[used])) if np.any(used) else 0.0


def _map_contribution(
    before: FloatArray, fitted: dict[int, FloatArray], columns: dict[int, int], var: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Per-axis energy the map removes from ``before`` (n, 6) and its z against what
    ``r`` fitted noise columns remove alone (``r v`` on average, std ``sqrt(2 r) v``)."""
    gain, z = np.zeros(6), np.zeros(6)
    for a, f in fitted.items():
        gain[a] = float(np.sum(before[:, a] ** 2) - np.sum((before[:, a] - f) ** 2))
        r = columns[a]
        z[a] = (gain[a] - r * var[a]) / (math.sqrt(2.0 * r) * var[a]) if r else 0.0
    return gain, z


def beyond_local_map(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    stage1: list[FittedCandidate],
    contrib1: Contributions,
    parts: tuple[PartData, PartData, PartData],
    select: Any,
    cache: dict,
    *,
    axes: Sequence[int],
    knot_spacing: float,
) -> LocalMap:
    """Stage 2 (module docstring): project stage 1's remainder off the per-log map and
    select loop effects in it with ``select(candidates, single_nl, train, heldout, cache)
    -> (fitted, steps)`` (the stage-1 selection rules)."""
    train, heldout, test = parts
    model = CandidateSet([f.candidate for f in stage1], [f.nonlinear for f in stage1])
    theta = np.concatenate([f.theta for f in stage1]) if stage1 else np.zeros(0)
    projected = []
    fitted_map: dict[int, FloatArray] = {}
    columns: dict[int, int] = {}
    generic = [c for c in candidates if c.kind == GENERIC_KIND and c.name != "static_map"]
    for part in parts:
        assert part.y is not None
        residual = part.y - predict_blocks(model.blocks(part, cache), theta, part.n)
        p, fitted = project_part(part, residual, axes, knot_spacing, generic, cache)
        projected.append(p)
        if part is test:
            fitted_map = fitted
            assert p.projector is not None
            columns = {a: p.projector[a].shape[1] for a in p.projector}
            test_before = residual
    tr, he, te = projected
    loop, skipped = [], []
    for c in candidates:
        if c.kind not in LOOP_KINDS or c.name in contrib1.names:
            continue
        share = surviving_share(c, single_nl.get(c.name, {}), train, tr, cache)
        (loop if share >= MIN_SURVIVING_SHARE else skipped).append((c, share))
    fitted2, steps = select([c for c, _ in loop], single_nl, tr, he, cache) if loop else ([], [])
    steps = [
        {
            "candidate": c.name,
            "stage": "beyond per-log map",
            "accepted": False,
            "surviving_share": share,
            "reason": "confounded with the per-log map and offset (its signature is mostly "
            "removed by them)",
        }
        for c, share in skipped
    ] + steps
    var = test.noise_floor.whitened_variance(test.whitener.noise) if test.whitener else np.ones(6)
    map_gain, map_z = _map_contribution(test_before, fitted_map, columns, np.asarray(var))
    contrib2 = contributions(fitted2, tr, te, cache)
    merged = Contributions(
        names=contrib1.names + [LOCAL_MAP_NAME] + contrib2.names,
        kinds=contrib1.kinds + [GENERIC_KIND] + contrib2.kinds,
        gain=np.vstack([contrib1.gain, map_gain[None, :], contrib2.gain]),
        z=np.vstack([contrib1.z, map_z[None, :], contrib2.z]),
        ssr_final=contrib2.ssr_final,
    )
    theta2 = np.concatenate([f.theta for f in fitted2]) if fitted2 else np.zeros(0)
    model2 = CandidateSet([f.candidate for f in fitted2], [f.nonlinear for f in fitted2])
    assert te.y is not None
    test_residual = te.y - predict_blocks(model2.blocks(te, cache), theta2, te.n)
    findings = {
        AXIS_NAMES[a]: {
            "force_rms": map_force_rms(test, stage1, a, knot_spacing),
            "columns": columns[a],
        }
        for a in fitted_map
    }
    return LocalMap(fitted2, merged, findings, steps, test_residual)
