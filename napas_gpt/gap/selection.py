r"""Attribution: fit candidates to the gap, rank them on held-out data, decide significance.

:func:`attribute` runs named stages: the noise floors (:func:`estimate_floors`, the
two-step estimate of :mod:`napas_gpt.gap.noise`; each part, training and held-out, gets
its own floor, its library residual, so held-out energies are compared with the floor of
the same noise realisation), the single fits and the ranking (:func:`rank_candidates`),
greedy forward selection (:func:`forward_select`), the joint refinement and final fit
(:func:`final_fit`), and the decision (:func:`decide`).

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
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.gap.bootstrap import (
    BlockResampler,
    confusion_pairs,
    energy_interval,
    selection_frequency,
)
from napas_gpt.gap.config import AttributionSection, NoiseSection, SignificanceSection, section
from napas_gpt.gap.fit import (
    Block,
    CandidateSet,
    LinearFit,
    PartData,
    PartStats,
    library_residual,
    noise_product_var,
    nonlinear_on_bound,
    part_stats,
    predict_blocks,
    search_nonlinear,
    split_theta,
)
from napas_gpt.gap.noise import NoiseModel, estimate_noise
from napas_gpt.gap.terms import Candidate, FittedCandidate
from napas_gpt.gap.verdict import GENERIC_KIND, Verdicts, axis_verdicts, contributions

FloatArray = NDArray[np.float64]

__all__ = [
    "Attribution",
    "Ranking",
    "RankRow",
    "Selection",
    "attribute",
    "estimate_floors",
    "final_fit",
    "forward_select",
    "rank_candidates",
]

#: Block length of the block-robust standard errors [s].
STD_CLUSTER_S = 0.5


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
            "on_bound": list(self.on_bound),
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
    #: Per-axis verdicts on the test part (:mod:`napas_gpt.gap.verdict`).
    verdicts: Verdicts | None = None
    #: Every term the selection accepted (named and generic), fitted, in order.
    accepted: list[FittedCandidate] = field(default_factory=list)
    #: The test part's stats and noise floor (the reported figures' data).
    test_stats: PartStats | None = None
    test_noise: NoiseModel | None = None
    #: Every candidate's nonlinear parameters fitted alone (training part).
    single_nonlinear: dict[str, dict[str, float]] = field(default_factory=dict)
    #: Block-bootstrap intervals, selection frequency, confusion pairs (:mod:`.bootstrap`).
    uncertainty: dict[str, Any] = field(default_factory=dict)


def _pct(num: float, den: float) -> float:
    return float(100.0 * num / den) if den > 0 else 0.0


def _z_score(gain: float, var: float) -> float:
    """Held-out improvement over twice its noise-only std (the statistic of rule (1))."""
    return gain / (2.0 * math.sqrt(var)) if var > 0 else (math.inf if gain > 0 else 0.0)


# --------------------------------------------------------------------------------------
# Stage 1: noise floors and the single candidates' nonlinear parameters
# --------------------------------------------------------------------------------------


def estimate_floors(
    candidates: Sequence[Candidate],
    train: PartData,
    heldout: PartData,
    noise_cfg: NoiseSection,
    cache: dict,
    test: PartData | None = None,
) -> tuple[NoiseModel, dict[str, dict[str, float]]]:
    """The final noise model (both parts whitened with it, the held-out part given its own
    floor) and each candidate's nonlinear parameters fitted alone on the training part."""
    fs = train.signals.fs
    band, res_band = tuple(noise_cfg.band_hz), tuple(noise_cfg.residual_band_hz)
    corner = float(noise_cfg.weight_corner_hz)
    # 1. Initial noise model from the raw gap (inflated by broadband gaps; weights only).
    target_train = np.where(np.isfinite(train.target), train.target, 0.0)
    noise = estimate_noise(
        target_train, train.segments, fs, band, corner, int(noise_cfg.nperseg), "raw gap"
    )
    train.prepare(noise)
    single_nl = {c.name: {} for c in candidates if c.kind == GENERIC_KIND}
    base = generic_blocks(candidates, single_nl, train, cache)
    for c in candidates:
        if c.kind != GENERIC_KIND:
            single_nl[c.name] = search_nonlinear(c, None, base, train, cache)

    def residual_floor(part: PartData, source: str) -> NoiseModel:
        full = CandidateSet(list(candidates), [single_nl[c.name] for c in candidates])
        return estimate_noise(
            library_residual(full, part, cache),
            part.segments,
            fs,
            res_band,
            corner,
            int(noise_cfg.residual_nperseg),
            source,
        )

    # 2. With the library's gaps removed, the band can reach down to where the white force
    # noise dominates (its share at 250 Hz is a few % of the sensor part: badly determined).
    noise = residual_floor(train, "training residual of the library")
    # 3. Re-whiten with the final noise model and refine the single fits.
    cache.clear()
    train.prepare(noise)
    heldout.prepare(noise)
    base = generic_blocks(candidates, single_nl, train, cache)
    for c in candidates:
        if c.kind != GENERIC_KIND:
            single_nl[c.name] = search_nonlinear(
                c, single_nl[c.name], base, train, cache, local=True
            )
    # The held-out part's own noise floor, from the residual of the whole library fitted
    # to it (a nuisance: 2 numbers per axis). The held-out energies are then compared with
    # the floor of the same noise realisation, which removes most of its +-sqrt(2/n)
    # energy fluctuation from the excess (it matters for noise-like gaps).
    heldout.floor = residual_floor(heldout, "held-out residual of the library")
    if test is not None and test is not heldout:
        test.prepare(noise)
        test.floor = residual_floor(test, "test residual of the library")
    return noise, single_nl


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
        z = _z_score(current_ssr - ssr, noise_product_var(pred - current_pred, heldout))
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


# --------------------------------------------------------------------------------------
# Stage 2: every candidate alone, ranked on held-out data
# --------------------------------------------------------------------------------------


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
    singles = []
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
        ref_axes = np.sum((heldout.y - ref_h) ** 2, axis=0)
        ssr_h_axes = np.sum((heldout.y - pred_h) ** 2, axis=0)
        gain = float(ref_axes.sum() - ssr_h_axes.sum())
        z = _z_score(gain, noise_product_var(pred_h - ref_h, heldout))
        if not is_generic:
            # Also significant on its own (from nothing) qualifies it for the selection,
            # where it may replace the generic terms it explains with fewer parameters.
            plain = CandidateSet([c], [nl])
            th1, _ = fit_t.solve(plain.blocks(train, cache))
            p1 = predict_blocks(plain.blocks(heldout, cache), th1, heldout.n)
            gain1 = ss_h - float(np.sum((heldout.y - p1) ** 2))
            plain_ok[c.name] = bool(
                gain1 > 0 and _z_score(gain1, noise_product_var(p1, heldout)) > z_crit
            )
            th = split_theta(th, model.blocks(train, cache))[-1]
            ssr_t = ssr_t - ssr0_t + ss_t  # its training share beyond the generic terms
        singles.append((c, nl, th, ssr_t, gain, z, ref_axes - ssr_h_axes, pred_h - ref_h))
    # The held-out gap above the floor: the excess energy, but at least what the best
    # candidate removes (below the omnibus detection limit the excess estimate is noisier
    # than a good candidate's gain).
    best_gain = max((s[4] for s in singles if s[5] > z_crit), default=0.0)
    sigma_h = float(np.sqrt(np.sum(stats_h.noise_std**2)))
    gap_energy = max(ss_h - n_h, best_gain, z_crit * sigma_h, 1e-300)
    gap_axes = np.maximum(stats_h.excess(), 0.0)
    rows = []
    for c, nl, th, ssr_t, gain, z, gain_axes, pred_h in singles:
        active = np.any(pred_h != 0, axis=0)
        per_axis = {}
        for i, a in enumerate(AXIS_NAMES):
            if active[i]:
                den = max(gap_axes[i], gain_axes[i], z_crit * stats_h.noise_std[i], 1e-300)
                per_axis[a] = _pct(gain_axes[i], den)
        rows.append(
            RankRow(
                effect=c.name,
                kind=c.kind,
                explained_heldout_pct=_pct(gain, gap_energy),
                explained_heldout_total_pct=_pct(gain, ss_h),
                explained_train_pct=_pct(ss_t - ssr_t, ss_t),
                z_score=float(z),
                significant=bool(z > z_crit),
                params=c.parameters(th, nl),
                per_axis_explained_pct=per_axis,
                on_bound=nonlinear_on_bound(c, nl),
            )
        )
    rows.sort(key=lambda r: r.explained_heldout_pct, reverse=True)
    bounded = {r.effect for r in rows if r.on_bound}
    alone_ok = {
        s[0].name: bool(
            ((s[5] > z_crit and s[4] > 0) or plain_ok.get(s[0].name, False))
            and s[0].name not in bounded
        )
        for s in singles
    }
    return Ranking(rows, alone_ok, stats_h, stats_t, gap_energy, sigma_h, generic)


# --------------------------------------------------------------------------------------
# Stage 3: greedy forward selection on held-out improvement
# --------------------------------------------------------------------------------------


@dataclass
class Selection:
    """The accepted candidates (in order), their nonlinear parameters and the steps."""

    candidates: list[Candidate]
    nonlinear: list[dict[str, float]]
    steps: list[dict[str, Any]]


def forward_select(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    train: PartData,
    heldout: PartData,
    ranking: Ranking,
    sig: SignificanceSection,
    cache: dict,
) -> Selection:
    """Greedy forward selection under rules (1)-(3) of the module docstring."""
    assert heldout.y is not None
    z_crit, min_step = float(sig.z_critical), float(sig.min_step_fraction)
    fit_t, fit_h = LinearFit(train), LinearFit(heldout)
    n_h = float(ranking.stats_h.noise.sum())
    out = Selection([], [], [])
    current_pred = np.zeros_like(heldout.y)
    current_ssr = float(ranking.stats_h.ss.sum())
    # No omnibus "is anything left" test here: a candidate's own z-test is far more
    # powerful than the excess-energy test, and it guards against chance fits itself.
    rejected: set[str] = set()
    nl_now = dict(single_nl)
    while len(out.candidates) < int(sig.max_effects):
        trials: dict[bool, tuple] = {}
        retry = _research_nonlinear(candidates, out, nl_now, ranking, train, cache)
        for c in candidates:
            # (3) a candidate must also explain held-out gap on its own (a named effect:
            # beyond the generic terms): one that only mops up the misfit of an imperfectly
            # modelled effect (negative alone) is not a second effect. A candidate whose
            # nonlinear parameter could not be fitted alone (a delay hidden by a larger
            # effect) is searched again beyond the selected terms and may enter then.
            if c in out.candidates or c.name in rejected:
                continue
            if not (ranking.alone_ok[c.name] or c.name in retry):
                continue
            model = CandidateSet(out.candidates + [c], out.nonlinear + [nl_now[c.name]])
            th, _ = fit_t.solve(model.blocks(train, cache))
            ssr = fit_h.evaluate(model.blocks(heldout, cache), th)
            key = c.kind == GENERIC_KIND
            if key not in trials or ssr < trials[key][1]:
                trials[key] = (c, ssr, th, model)
        if not trials:
            break
        best, beat = _versus_nuisance(
            trials, out, ranking.nuisance, single_nl, train, heldout, cache, z_crit
        )
        if best is None:
            # The nuisance model explains significantly more than the best named effect:
            # it enters as a block, and named effects are then judged beyond it.
            for c in ranking.nuisance:
                if c not in out.candidates:
                    out.candidates.append(c)
                    out.nonlinear.append(single_nl[c.name])
            model = CandidateSet(out.candidates, out.nonlinear)
            th, _ = fit_t.solve(model.blocks(train, cache))
            pred = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
            ssr = fit_h.evaluate(model.blocks(heldout, cache), th)
            out.steps.append(
                {
                    "candidate": "+".join(c.name for c in ranking.nuisance),
                    "heldout_gain": current_ssr - ssr,
                    "z_score": float(
                        _z_score(current_ssr - ssr, noise_product_var(pred - current_pred, heldout))
                    ),
                    "fraction_of_remaining": math.nan,
                    "nuisance": True,
                    "accepted": True,
                    **beat,
                }
            )
            current_pred, current_ssr = pred, ssr
            continue
        c, ssr, th, model = best
        pred = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
        gain = current_ssr - ssr
        z = _z_score(gain, noise_product_var(pred - current_pred, heldout))
        # What is left above the floor cannot be known better than z sigma_E: a step must
        # explain a share of at least that (a remainder "at the floor" is not free).
        left = max(current_ssr - n_h, z_crit * ranking.sigma_h)
        step = {
            "candidate": c.name,
            "heldout_gain": gain,
            "z_score": float(z),
            "fraction_of_remaining": gain / left if left > 0 else math.inf,
            **beat,
        }
        step["accepted"] = bool(z > z_crit and gain >= min_step * left and gain > 0)
        out.steps.append(step)
        if not step["accepted"]:
            # Another term may still pass: a small generic term rejected here must not end
            # the search for a named effect (and the other way round).
            rejected.add(c.name)
            continue
        out.candidates.append(c)
        out.nonlinear.append(nl_now[c.name])
        current_pred, current_ssr = pred, ssr
    return out


def _research_nonlinear(
    candidates: Sequence[Candidate],
    selection: Selection,
    nl_now: dict[str, dict[str, float]],
    ranking: Ranking,
    train: PartData,
    cache: dict,
) -> set[str]:
    """Candidates whose nonlinear parameters failed alone (on a bound, or not significant
    alone), searched again with the selected terms fitted beside them; returns those that
    now end inside their range (``nl_now`` updated)."""
    if not selection.candidates:
        return set()
    bounded = {r.effect for r in ranking.rows if r.on_bound}
    others = CandidateSet(selection.candidates, selection.nonlinear).blocks(train, cache)
    out = set()
    for c in candidates:
        if c in selection.candidates or not c.nonlinear_bounds():
            continue
        if ranking.alone_ok[c.name] and c.name not in bounded:
            continue
        nl = search_nonlinear(c, None, others, train, cache)
        if not nonlinear_on_bound(c, nl):
            nl_now[c.name] = nl
            out.add(c.name)
    return out


def _versus_nuisance(
    trials: dict[bool, tuple],
    selection: Selection,
    nuisance: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    train: PartData,
    heldout: PartData,
    cache: dict,
    z_crit: float,
) -> tuple[tuple | None, dict[str, Any]]:
    """The step's term, or None for "the nuisance model first".

    A named effect must beat the generic terms: the best named effect is taken unless the
    remaining nuisance model, fitted jointly, explains significantly more,
    ``(SSR_named - SSR_nuisance) / (2 sqrt(var((p_nuisance - p_named) . n))) > z``. A
    named effect that explains as much with fewer parameters (a tilt against the
    static-map polynomial) is preferred; one that explains only a part of what the
    generic terms do (a gain error standing in for a mass error) is not.
    """
    named, generic = trials.get(False), trials.get(True)
    left = [c for c in nuisance if c not in selection.candidates]
    if named is None:
        return (None if left else generic), {}
    if not left:
        return named, {}
    model = CandidateSet(
        selection.candidates + left, selection.nonlinear + [single_nl[c.name] for c in left]
    )
    th, _ = LinearFit(train).solve(model.blocks(train, cache))
    p_nuis = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
    ssr_nuis = LinearFit(heldout).evaluate(model.blocks(heldout, cache), th)
    p_named = predict_blocks(named[3].blocks(heldout, cache), named[2], heldout.n)
    z = _z_score(named[1] - ssr_nuis, noise_product_var(p_nuis - p_named, heldout))
    info = {"versus_nuisance": [c.name for c in left], "z_nuisance_better": float(z)}
    return (None if z > z_crit else named), info


# --------------------------------------------------------------------------------------
# Stage 4: joint refinement and the final fit
# --------------------------------------------------------------------------------------


def final_fit(
    selection: Selection, train: PartData, heldout: PartData, cache: dict
) -> tuple[list[FittedCandidate], FloatArray]:
    """Refine the selected set's nonlinear parameters jointly, fit it on the training part;
    returns the fitted candidates and the held-out whitened residual."""
    assert heldout.y is not None
    selected, sel_nl = selection.candidates, selection.nonlinear
    if len(selected) > 1:
        for i, c in enumerate(selected):
            if not c.nonlinear_bounds():
                continue
            others = CandidateSet(
                [s for j, s in enumerate(selected) if j != i],
                [n for j, n in enumerate(sel_nl) if j != i],
            ).blocks(train, cache)
            sel_nl[i] = search_nonlinear(c, sel_nl[i], others, train, cache, local=True)
    if not selected:
        return [], heldout.y.copy()
    fit_t = LinearFit(train)
    model = CandidateSet(selected, sel_nl)
    bt = model.blocks(train, cache)
    th, _ = fit_t.solve(bt)
    th_std = fit_t.standard_errors(bt, th, int(round(STD_CLUSTER_S * train.signals.fs)))
    fitted = [
        FittedCandidate(c, np.asarray(t), dict(nl), np.asarray(t_std))
        for c, nl, t, t_std in zip(selected, sel_nl, split_theta(th, bt), split_theta(th_std, bt))
    ]
    residual = heldout.y - predict_blocks(model.blocks(heldout, cache), th, heldout.n)
    return fitted, residual


# --------------------------------------------------------------------------------------
# Stage 5: the decision, per axis on the test part
# --------------------------------------------------------------------------------------


def attribute(
    candidates: Sequence[Candidate],
    train: PartData,
    heldout: PartData,
    cfg: AttributionSection | Any = None,
    *,
    test: PartData | None = None,
) -> Attribution:
    """Fit, rank and select candidates (module docstring); ``cfg`` is ``gap.attribution``
    (:class:`~napas_gpt.gap.config.AttributionSection` or a mapping of its keys).

    ``heldout`` ranks and selects; ``test`` (default: ``heldout`` itself) gives the
    reported figures and the per-axis verdicts (:mod:`napas_gpt.gap.verdict`).
    """
    cfg = section(AttributionSection, cfg, "gap.attribution")
    sig = cfg.significance
    candidates = list(candidates)
    cache: dict = {}
    noise, single_nl = estimate_floors(candidates, train, heldout, cfg.noise, cache, test)
    test = heldout if test is None else test
    ranking = rank_candidates(candidates, single_nl, train, heldout, sig, cache)
    selection = forward_select(candidates, single_nl, train, heldout, ranking, sig, cache)
    fitted, _ = final_fit(selection, train, heldout, cache)
    assert test.y is not None
    z_crit, excess_min = float(sig.z_critical), float(sig.gap_excess_min)
    stats_test = part_stats(test.y, test)
    contrib = contributions(fitted, train, test, cache)
    verdicts = axis_verdicts(
        contrib,
        stats_test,
        z_critical=z_crit,
        gap_excess_min=excess_min,
        min_axis_share=float(sig.min_axis_share),
        min_explained=float(sig.min_explained),
    )
    by_name = {f.name: f for f in fitted}
    selected = [by_name[n] for n in verdicts.selected]
    partial = [by_name[n] for n in verdicts.partial]
    # The re-simulation adds the named effects and the generic terms: what the sim would
    # have to gain to match the machine (the generic part is reported, not asserted).
    final_res = test.y - np.asarray(
        predict_blocks(
            CandidateSet([f.candidate for f in fitted], [f.nonlinear for f in fitted]).blocks(
                test, cache
            ),
            np.concatenate([f.theta for f in fitted]) if fitted else np.zeros(0),
            test.n,
        )
    )
    uncertainty = _uncertainty(
        candidates,
        single_nl,
        ranking,
        selection,
        verdicts,
        train,
        heldout,
        test,
        final_res,
        cfg,
        cache,
    )
    stats_t = ranking.stats_t
    present_h = stats_test.present(z_crit, excess_min)
    present_t = stats_t.present(z_crit, excess_min)
    return Attribution(
        top_effect=verdicts.top_effect,
        selected=selected,
        partial=partial,
        ranking=ranking.rows,
        steps=selection.steps,
        noise=noise,
        heldout_noise=test.noise_floor,
        heldout_stats=stats_test,
        train_stats=stats_t,
        gap_present_axes=[a for a, p, q in zip(AXIS_NAMES, present_h, present_t) if p or q],
        explained_pct=verdicts.explained_pct,
        decision=verdicts.decision,
        final_heldout_residual=final_res,
        heldout_gap_energy=verdicts.gap_energy,
        heldout_selected_gain=float(np.maximum(contrib.gain, 0.0).sum()),
        settings={
            "z_critical": z_crit,
            "min_step_fraction": float(sig.min_step_fraction),
            "min_explained": float(sig.min_explained),
            "min_axis_share": float(sig.min_axis_share),
            "gap_excess_min": excess_min,
            "max_effects": int(sig.max_effects),
            "noise_band_hz": list(noise.band_hz),
            "weight_corner_hz": float(cfg.noise.weight_corner_hz),
        },
        verdicts=verdicts,
        accepted=fitted,
        test_stats=stats_test,
        test_noise=test.noise_floor,
        single_nonlinear=single_nl,
        uncertainty=uncertainty,
    )


def _uncertainty(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    ranking: Ranking,
    selection: Selection,
    verdicts: Verdicts,
    train: PartData,
    heldout: PartData,
    test: PartData,
    final_res: FloatArray,
    cfg: AttributionSection,
    cache: dict,
) -> dict[str, Any]:
    """Explained-share intervals, selection frequency and confusion pairs (module
    :mod:`napas_gpt.gap.bootstrap`)."""
    boot, sig = cfg.bootstrap, cfg.significance
    accepted = [c.name for c in selection.candidates]
    runners = [
        r.effect
        for r in ranking.rows
        if r.effect not in accepted and r.kind != "generic" and r.significant
    ][:3]
    out: dict[str, Any] = {
        "confusion": confusion_pairs(
            candidates, single_nl, accepted + runners, train, heldout, cache
        )
    }
    if int(boot.n_resamples) <= 0:
        return out
    assert test.y is not None and test.whitener is not None
    weights = test.whitener.noise
    floor = test.noise_floor
    axes = [i for i, a in enumerate(AXIS_NAMES) if verdicts.per_axis[a].verdict != "none"]
    intervals = energy_interval(
        BlockResampler.of(test, float(boot.block_s)),
        test.y,
        final_res,
        floor.whitened_variance(weights),
        floor.whitened_energy_std_per_sample(weights),
        axes,
        float(sig.z_critical),
        int(boot.n_resamples),
        int(boot.seed),
    )
    assert heldout.whitener is not None
    noise_var = float(np.max(heldout.noise_floor.whitened_variance(heldout.whitener.noise)))
    frequency = selection_frequency(
        candidates,
        single_nl,
        ranking.alone_ok,
        train,
        heldout,
        cache,
        z_critical=float(sig.z_critical),
        min_step_fraction=float(sig.min_step_fraction),
        max_effects=int(sig.max_effects),
        noise_var=noise_var,
        block_s=float(boot.block_s),
        n_resamples=int(boot.n_resamples),
        seed=int(boot.seed) + 1,
    )
    out.update(
        explained_ci=intervals["explained_ci"],
        per_axis_explained_ci={
            AXIS_NAMES[a]: v for a, v in intervals["per_axis_explained_ci"].items()
        },
        selection_frequency=frequency,
        n_resamples=int(boot.n_resamples),
        block_s=float(boot.block_s),
    )
    return out
