r"""Ranking: every candidate fitted on the training part and scored on held-out data.

A generic term (:mod:`napas_gpt.gap.generic_candidates`) is scored alone; a named effect
beyond the *nuisance model* (:func:`nuisance_model`: the forward selection of the generic
terms alone under the held-out rule) -- and also alone, which qualifies it for the
selection (:mod:`napas_gpt.gap.forward`), where it may replace generic terms it explains
with fewer parameters. Rules and statistics in :mod:`napas_gpt.gap.selection`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import numpy as np

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.gap.config import SignificanceSection
from napas_gpt.gap.fit import (
    Block,
    CandidateSet,
    LinearFit,
    PartData,
    PartStats,
    noise_product_var,
    nonlinear_on_bound,
    part_stats,
    predict_blocks,
    split_theta,
)
from napas_gpt.gap.terms import GENERIC_KIND, Candidate

__all__ = ["RankRow", "Ranking", "generic_blocks", "nuisance_model", "rank_candidates"]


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
    #: Nonlinear parameters that ended on their search bound: not identified, so the
    #: candidate is not selectable (its fit is the search range, not the data).
    on_bound: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Every field, in field order (deep copies, as the JSON report wants plain values)."""
        return asdict(self)


def _pct(num: float, den: float) -> float:
    return float(100.0 * num / den) if den > 0 else 0.0


def z_score(gain: float, var: float) -> float:
    """Held-out improvement over twice its noise-only std (the statistic of rule (1))."""
    return gain / (2.0 * math.sqrt(var)) if var > 0 else (math.inf if gain > 0 else 0.0)


def nuisance_model(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    train: PartData,
    heldout: PartData,
    sig: SignificanceSection,
    cache: dict,
) -> list[Candidate]:
    """The generic terms a named effect is ranked beyond: a forward selection among the
    generic terms alone, under the held-out rule (a generic term that does not transfer
    to the held-out data -- a static-map polynomial extrapolated to another region -- is
    not part of it, or it would make every named effect look good by repairing it)."""
    generic = [c for c in candidates if c.kind == GENERIC_KIND]
    if not generic:
        return []
    assert heldout.y is not None
    z_crit = float(sig.z_critical)
    fit_t, fit_h = LinearFit(train), LinearFit(heldout)
    chosen: list[Candidate] = []
    current_pred = np.zeros_like(heldout.y)
    current_ssr = float(np.sum(heldout.y**2))
    while True:
        best = None
        for c in generic:
            if c in chosen:
                continue
            model = CandidateSet(chosen + [c], [single_nl[k.name] for k in chosen + [c]])
            th, _ = fit_t.solve(model.blocks(train, cache))
            ssr = fit_h.evaluate(model.blocks(heldout, cache), th)
            if best is None or ssr < best[1]:
                best = (c, ssr, th, model)
        if best is None:
            return chosen
        c, ssr, th, model = best
        pred = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
        z = z_score(current_ssr - ssr, noise_product_var(pred - current_pred, heldout))
        if not z > z_crit:
            return chosen
        chosen.append(c)
        current_pred, current_ssr = pred, ssr


def generic_blocks(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    part: PartData,
    cache: dict,
) -> list[Block]:
    """The generic terms' blocks on ``part`` (the base a named effect is fitted beyond)."""
    generic = [c for c in candidates if c.kind == GENERIC_KIND]
    return CandidateSet(generic, [single_nl.get(c.name, {}) for c in generic]).blocks(part, cache)


@dataclass
class Ranking:
    """The single fits: ranking rows and the held-out energies they are measured against."""

    rows: list[RankRow]
    alone_ok: dict[str, bool]
    stats_h: PartStats
    stats_t: PartStats
    gap_energy: float
    sigma_h: float
    #: The nuisance model (:func:`nuisance_model`), in its order of selection.
    nuisance: list[Candidate] = field(default_factory=list)


ROUNDING_REL = 1e-9
"""Relative size of a held-out prediction change taken as rounding (of a refit with one
more, collinear, term), not as an effect."""


def _heldout_gain(
    pred: FloatArray, ref: FloatArray, heldout: PartData
) -> tuple[float, FloatArray, float]:
    """What the held-out prediction ``pred`` removes beyond ``ref``: the energy drop ``D``,
    its per-axis drops ``D_a`` (6,) and its ``z`` (rule (1)).

    A change below :data:`ROUNDING_REL` of the predictions' norm is no change: a named
    effect exactly in the span of the generic terms (a frame coupling with a constant
    pose is a z offset) changes the prediction by rounding only, and its ``z``, rounding
    over rounding, would be arbitrary (|z| ~ 50 seen) and could read as significant.
    """
    assert heldout.y is not None
    change = float(np.linalg.norm(pred - ref))
    if change <= ROUNDING_REL * max(float(np.linalg.norm(pred)), float(np.linalg.norm(ref))):
        return 0.0, np.zeros(pred.shape[1]), 0.0
    ref_axes = np.sum((heldout.y - ref) ** 2, axis=0)
    ssr_axes = np.sum((heldout.y - pred) ** 2, axis=0)
    gain = float(ref_axes.sum() - ssr_axes.sum())
    return gain, ref_axes - ssr_axes, z_score(gain, noise_product_var(pred - ref, heldout))


def _significant_alone(pred: FloatArray, heldout: PartData, ss_h: float, z_crit: float) -> bool:
    """Whether the held-out prediction ``pred`` of a candidate fitted alone (from nothing)
    lowers the held-out energy ``ss_h`` by rule (1)."""
    assert heldout.y is not None
    gain = ss_h - float(np.sum((heldout.y - pred) ** 2))
    return bool(gain > 0 and z_score(gain, noise_product_var(pred, heldout)) > z_crit)


def _per_axis_explained(
    gain_axes: FloatArray, delta: FloatArray, stats_h: PartStats, z_crit: float
) -> dict[str, float]:
    """Per axis the candidate acts on (``delta``: its held-out prediction change), the
    share ``100 D_a / max(E_a, D_a, z sigma_E,a)`` (%) of that axis' held-out gap."""
    active = np.any(delta != 0, axis=0)
    gap_axes = np.maximum(stats_h.excess(), 0.0)
    return {
        a: _pct(gain_axes[i], max(gap_axes[i], gain_axes[i], z_crit * stats_h.noise_std[i], 1e-300))
        for i, a in enumerate(AXIS_NAMES)
        if active[i]
    }


class _Scored(NamedTuple):
    """One candidate fitted on the training part and scored on the held-out part."""

    candidate: Candidate
    nonlinear: dict[str, float]
    theta: FloatArray
    ssr_train: float
    gain: float
    z: float
    gain_axes: FloatArray
    delta: FloatArray


def rank_candidates(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    train: PartData,
    heldout: PartData,
    sig: SignificanceSection,
    cache: dict,
) -> Ranking:
    """Fit each candidate on the training part and score it on the held-out part: a
    generic term alone, a named effect beyond all the generic terms (fitted with them; its
    gain is what it adds to theirs)."""
    assert train.y is not None and heldout.y is not None
    z_crit = float(sig.z_critical)
    fit_t = LinearFit(train)
    stats_h, stats_t = part_stats(heldout.y, heldout), part_stats(train.y, train)
    ss_h, n_h = float(stats_h.ss.sum()), float(stats_h.noise.sum())
    ss_t = float(np.sum(train.y**2))
    generic = nuisance_model(candidates, single_nl, train, heldout, sig, cache)
    base = CandidateSet(generic, [single_nl[c.name] for c in generic])
    th0, ssr0_t = fit_t.solve(base.blocks(train, cache))
    pred0_h = predict_blocks(base.blocks(heldout, cache), th0, heldout.n)
    singles: list[_Scored] = []
    plain_ok: dict[str, bool] = {}
    for c in candidates:
        nl = single_nl[c.name]
        is_generic = c.kind == GENERIC_KIND
        model = (
            CandidateSet([c], [nl])
            if is_generic
            else CandidateSet(generic + [c], base.nonlinear + [nl])
        )
        th, ssr_t = fit_t.solve(model.blocks(train, cache))
        pred_h = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
        ref_h = np.zeros_like(pred_h) if is_generic else pred0_h
        gain, gain_axes, z = _heldout_gain(pred_h, ref_h, heldout)
        if not is_generic:
            # Also significant on its own (from nothing) qualifies it for the selection,
            # where it may replace the generic terms it explains with fewer parameters.
            plain = CandidateSet([c], [nl])
            th1, _ = fit_t.solve(plain.blocks(train, cache))
            p1 = predict_blocks(plain.blocks(heldout, cache), th1, heldout.n)
            plain_ok[c.name] = _significant_alone(p1, heldout, ss_h, z_crit)
            th = split_theta(th, model.blocks(train, cache))[-1]
            ssr_t = ssr_t - ssr0_t + ss_t  # its training share beyond the generic terms
        singles.append(_Scored(c, nl, th, ssr_t, gain, z, gain_axes, pred_h - ref_h))
    # The held-out gap above the floor: the excess energy, but at least what the best
    # candidate removes (below the omnibus detection limit the excess estimate is noisier
    # than a good candidate's gain).
    best_gain = max((s.gain for s in singles if s.z > z_crit), default=0.0)
    sigma_h = float(np.sqrt(np.sum(stats_h.noise_std**2)))
    gap_energy = max(ss_h - n_h, best_gain, z_crit * sigma_h, 1e-300)
    rows = [
        RankRow(
            effect=c.name,
            kind=c.kind,
            explained_heldout_pct=_pct(gain, gap_energy),
            explained_heldout_total_pct=_pct(gain, ss_h),
            explained_train_pct=_pct(ss_t - ssr_t, ss_t),
            z_score=float(z),
            significant=bool(z > z_crit),
            params=c.parameters(th, nl),
            per_axis_explained_pct=_per_axis_explained(gain_axes, delta, stats_h, z_crit),
            on_bound=nonlinear_on_bound(c, nl),
        )
        for c, nl, th, ssr_t, gain, z, gain_axes, delta in singles
    ]
    rows.sort(key=lambda r: r.explained_heldout_pct, reverse=True)
    bounded = {r.effect for r in rows if r.on_bound}
    alone_ok = {
        s.candidate.name: bool(
            ((s.z > z_crit and s.gain > 0) or plain_ok.get(s.candidate.name, False))
            and s.candidate.name not in bounded
        )
        for s in singles
    }
    return Ranking(rows, alone_ok, stats_h, stats_t, gap_energy, sigma_h, generic)
