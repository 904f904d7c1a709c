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
  a real share of what is left, which is not known better than ``z sigma_E``; a named
  effect also passes (2) on one axis ``a`` alone, with ``D_a``, ``SSR_old,a``, ``N_a`` and
  ``sigma_E,a = sqrt(2 N_a)`` of that axis and (1) on that axis' prediction change,
  whatever its pooled ``z`` and ``D``: pooled over axes, a large gap on one axis (the
  learned map's error on z) would hide an effect that explains most of another axis' gap
  (eddy drag on x and y), and its columns on that axis may even fit the training part's
  remainder there with a held-out loss larger than its gain elsewhere. Such an effect enters on
  the axes where it passes only (:class:`~napas_gpt.gap.terms.OnAxes`): on the others its
  columns would fit that axis' remainder (the map's error, through the measured z
  velocity of an eddy z damping). Beside an effect already named, a named effect that
  fails (2) passes it the other way round (2'): the selected terms with and without it
  refitted on the held-out part (its nonlinear parameters searched there) and scored on
  the training part pass (1) there, and by ``min_step_two_way`` of what is left (default
  0: significance both ways). A large effect of another form than its candidate (a drag
  that grows like ``s v``) leaves a misfit much larger than a second, real effect (a 0.4
  ms amplifier lag), and the lag's share of what is left is small; but a term that only
  soaks up one path's misfit does not also predict the other path. And
  (3) the candidate fitted alone also lowers the held-out energy with (1): a term that
  only mops up the misfit of another effect is not a second effect. Selection stops at
  the first rejected step (or ``max_effects``);
* generic terms (:mod:`napas_gpt.gap.generic_candidates`) compete in the same selection,
  and a named effect must beat them: the *nuisance model* is the forward selection of the
  generic terms alone (:func:`nuisance_model`); a named effect is ranked, and qualifies,
  by what it explains beyond it (or alone); at each step the best named effect is taken
  unless the remaining nuisance model, fitted jointly, explains significantly more (then
  the nuisance model enters as one block). So a named effect that explains as much with
  fewer parameters wins (a tilt against the static-map polynomial), and one that explains
  only part of what the generic terms do does not (a gain error standing in for a payload).
  A candidate whose nonlinear parameter failed alone (on a search bound: a delay hidden by
  a larger effect) is searched again beside the selected terms at each step. A rejected
  step does not end the selection: the next best term may still pass;
* stage 2 (:mod:`napas_gpt.gap.local_map`): on the remainder of the selection, with the
  learned map's error along each log and the generic terms refitted on each part (they
  do not transfer between paths), the loop effects not yet selected are ranked and
  selected again under the same rules (a commutation crosstalk of a few % of the map's
  residual is found there);
* outcome: per axis, on the *test* part (:mod:`napas_gpt.gap.verdict`), from which
  ``top_effect`` and ``selected`` are derived;
* a nonlinear parameter that ends on its search bound is not identified: that candidate
  is not selectable and the report flags it.

``explained_heldout_pct`` = 100 D / E: the share of the held-out gap above the noise floor,
``E = max(SS - N, best significant single D, z sigma_E)``, that a candidate fitted on the
training part removes (E is at least what the best candidate removes: near the detection
limit the excess estimate is noisier than a good candidate's gain).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import parse_axis
from napas_gpt.gap.bootstrap import (
    BlockResampler,
    confusion_pairs,
    energy_interval,
    selection_frequency,
)
from napas_gpt.gap.config import AttributionSection, NoiseSection, SignificanceSection, section
from napas_gpt.gap.fit import (
    CandidateSet,
    LinearFit,
    PartData,
    PartStats,
    library_residual,
    part_stats,
    predict_blocks,
    search_nonlinear,
    split_theta,
)
from napas_gpt.gap.forward import Selection, forward_select
from napas_gpt.gap.local_map import LocalMap, beyond_local_map
from napas_gpt.gap.noise import NoiseModel, estimate_noise
from napas_gpt.gap.ranking import Ranking, RankRow, generic_blocks, rank_candidates
from napas_gpt.gap.terms import GENERIC_KIND, Candidate, FittedCandidate, OnAxes, acting_axes
from napas_gpt.gap.verdict import (
    IDENTIFIED_T,
    Contributions,
    Verdicts,
    axis_verdicts,
    contributions,
    unidentified_effects,
)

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
    "rejudge",
]

#: Block length of the block-robust standard errors [s].
STD_CLUSTER_S = 0.5


@dataclass
class Attribution:
    """Outcome of :func:`attribute` (see the module docstring for the rule)."""

    top_effect: str
    selected: list[FittedCandidate]
    partial: list[FittedCandidate]
    ranking: list[RankRow]
    steps: list[dict[str, Any]]
    noise: NoiseModel
    #: The test part's noise floor and stats (the reported figures' data).
    heldout_noise: NoiseModel
    heldout_stats: PartStats
    gap_present_axes: list[str]
    explained_pct: float
    decision: str
    heldout_gap_energy: float = 0.0
    settings: dict[str, Any] = field(default_factory=dict)
    #: Per-axis verdicts on the test part (:mod:`napas_gpt.gap.verdict`).
    verdicts: Verdicts | None = None
    #: Every term the selection accepted (named and generic), fitted, in order.
    accepted: list[FittedCandidate] = field(default_factory=list)
    #: Every candidate's nonlinear parameters fitted alone (training part).
    single_nonlinear: dict[str, dict[str, float]] = field(default_factory=dict)
    #: Block-bootstrap intervals, selection frequency, confusion pairs (:mod:`.bootstrap`).
    uncertainty: dict[str, Any] = field(default_factory=dict)
    #: Per axis, the per-log map term of stage 2 (:mod:`.local_map`): force_rms [N], columns.
    local_map: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: The test-part contributions and the rules the verdicts were judged with.
    contributions: Contributions | None = None
    verdict_rules: dict[str, float] = field(default_factory=dict)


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


# --------------------------------------------------------------------------------------
# Stage 4: joint refinement and the final fit
# --------------------------------------------------------------------------------------


def final_fit(
    selection: Selection, train: PartData, heldout: PartData, cache: dict
) -> tuple[list[FittedCandidate], FloatArray]:
    """Refine the selected set's nonlinear parameters jointly, fit it on the training part
    (an optional shape term it does not identify is held at 0 and the set refitted);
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
    cluster = int(round(STD_CLUSTER_S * train.signals.fs))
    model = CandidateSet(selected, sel_nl)
    bt = model.blocks(train, cache)
    th, _ = fit_t.solve(bt)
    th_std = fit_t.standard_errors(bt, th, cluster)
    zero = _unidentified_optional(selected, sel_nl, split_theta(th, bt), split_theta(th_std, bt))
    if any(zero):
        # Refit without them: a shape term the logs cannot fix only blurs the errors of
        # the parameters they do fix (a drag at one constant speed: c + c_3 s^2 is known,
        # not its split).
        selected = [OnAxes(c, acting_axes(c), zero=z) if z else c for c, z in zip(selected, zero)]
        model = CandidateSet(selected, sel_nl)
        bt = model.blocks(train, cache)
        th, _ = fit_t.solve(bt)
        th_std = fit_t.standard_errors(bt, th, cluster)
    fitted = [
        FittedCandidate(c, np.asarray(t), dict(nl), np.asarray(t_std))
        for c, nl, t, t_std in zip(selected, sel_nl, split_theta(th, bt), split_theta(th_std, bt))
    ]
    residual = heldout.y - predict_blocks(model.blocks(heldout, cache), th, heldout.n)
    return fitted, residual


def _unidentified_optional(
    selected: Sequence[Candidate],
    nonlinear: Sequence[dict[str, float]],
    thetas: Sequence[FloatArray],
    stds: Sequence[FloatArray],
) -> list[tuple[str, ...]]:
    """Per candidate, its :attr:`~napas_gpt.gap.terms.Candidate.optional` columns that the
    fit leaves within :data:`~napas_gpt.gap.verdict.IDENTIFIED_T` standard errors of 0."""
    out = []
    for c, nl, theta, std in zip(selected, nonlinear, thetas, stds):
        names = c.basis_names(nl)
        held = set(getattr(c, "zero", ()))
        out.append(
            tuple(
                n
                for n, t, e in zip(names, theta, std)
                if n in c.optional and n not in held and not abs(t) >= IDENTIFIED_T * e
            )
        )
    return out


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
    parts = (train, heldout, test)
    ranking = rank_candidates(candidates, single_nl, train, heldout, sig, cache)
    selection = forward_select(candidates, single_nl, train, heldout, ranking, sig, cache)
    fitted, _ = final_fit(selection, train, heldout, cache)
    assert test.y is not None
    stats_test = part_stats(test.y, test)
    contrib = contributions(fitted, train, test, cache)
    stage2 = _stage2(candidates, single_nl, fitted, contrib, parts, cfg, cache)
    if stage2 is not None:
        contrib = stage2.contributions
        fitted = fitted + stage2.fitted
    rules = _verdict_rules(sig)
    verdicts = axis_verdicts(
        contrib, stats_test, **rules, unidentified=unidentified_effects(fitted)
    )
    by_name = {f.name: f for f in fitted}
    # The re-simulation adds the named effects and the generic terms: what the sim would
    # have to gain to match the machine (the generic part is reported, not asserted).
    final_res = stage2.test_residual if stage2 is not None else _residual(fitted, test, cache)
    uncertainty = _uncertainty(
        candidates, single_nl, ranking, selection, verdicts, parts, final_res, cfg, cache
    )
    present_h = stats_test.present(rules["z_critical"], rules["gap_excess_min"])
    present_t = ranking.stats_t.present(rules["z_critical"], rules["gap_excess_min"])
    return Attribution(
        top_effect=verdicts.top_effect,
        selected=[by_name[n] for n in verdicts.selected],
        partial=[by_name[n] for n in verdicts.partial],
        ranking=ranking.rows,
        steps=selection.steps + ([] if stage2 is None else stage2.steps),
        noise=noise,
        heldout_noise=test.noise_floor,
        heldout_stats=stats_test,
        gap_present_axes=[a for a, p, q in zip(AXIS_NAMES, present_h, present_t) if p or q],
        explained_pct=verdicts.explained_pct,
        decision=verdicts.decision,
        heldout_gap_energy=verdicts.gap_energy,
        settings=_settings(cfg, noise),
        verdicts=verdicts,
        accepted=fitted,
        single_nonlinear=single_nl,
        uncertainty=uncertainty,
        local_map={} if stage2 is None else stage2.findings,
        contributions=contrib,
        verdict_rules=rules,
    )


def _verdict_rules(sig: SignificanceSection) -> dict[str, float]:
    """The thresholds of the per-axis verdicts (:func:`axis_verdicts`' keywords)."""
    return {
        "z_critical": float(sig.z_critical),
        "gap_excess_min": float(sig.gap_excess_min),
        "min_axis_share": float(sig.min_axis_share),
        "min_explained": float(sig.min_explained),
    }


def _residual(fitted: Sequence[FittedCandidate], part: PartData, cache: dict) -> FloatArray:
    """What the fitted terms leave of ``part``'s gap (whitened)."""
    assert part.y is not None
    model = CandidateSet([f.candidate for f in fitted], [f.nonlinear for f in fitted])
    theta = np.concatenate([f.theta for f in fitted]) if fitted else np.zeros(0)
    return part.y - np.asarray(predict_blocks(model.blocks(part, cache), theta, part.n))


def _settings(cfg: AttributionSection, noise: NoiseModel) -> dict[str, Any]:
    """The rules and their thresholds, as the report states them."""
    sig = cfg.significance
    return {
        "z_critical": float(sig.z_critical),
        "min_step_fraction": float(sig.min_step_fraction),
        "min_step_two_way": float(sig.min_step_two_way),
        "min_explained": float(sig.min_explained),
        "min_axis_share": float(sig.min_axis_share),
        "local_map": {
            "enabled": bool(cfg.local_map.enabled),
            "axes": list(cfg.local_map.axes),
            "knot_spacing_m": float(cfg.local_map.knot_spacing_m),
        },
        "gap_excess_min": float(sig.gap_excess_min),
        "max_effects": int(sig.max_effects),
        "noise_band_hz": list(noise.band_hz),
        "weight_corner_hz": float(cfg.noise.weight_corner_hz),
    }


def rejudge(
    result: Attribution,
    rejected: Mapping[str, Sequence[str]],
    reason: str,
    accepted: Sequence[FittedCandidate],
) -> Attribution:
    """``result`` with the named effects of ``rejected`` (name -> axis names) no longer
    named on those axes, for ``reason`` (a step records it), and ``accepted`` (the terms
    restricted accordingly) as its accepted terms; the per-axis verdicts and what derives
    from them are judged again on the same test-part contributions."""
    if not rejected or result.verdicts is None or result.contributions is None:
        return result
    verdicts = axis_verdicts(
        result.contributions,
        result.heldout_stats,
        **result.verdict_rules,
        unidentified=unidentified_effects(result.accepted),
        off_axes=rejected,
    )
    every = {f.name: f for f in result.selected + result.partial}
    every.update({f.name: f for f in accepted})
    steps = result.steps + [
        {"candidate": n, "stage": "re-simulation", "accepted": False, "axes": list(a)}
        | {"reason": reason}
        for n, a in rejected.items()
    ]
    return replace(
        result,
        top_effect=verdicts.top_effect,
        selected=[every[n] for n in verdicts.selected if n in every],
        partial=[every[n] for n in verdicts.partial if n in every],
        steps=steps,
        explained_pct=verdicts.explained_pct,
        decision=verdicts.decision,
        verdicts=verdicts,
        accepted=list(accepted),
    )


def _stage2(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    fitted: list[FittedCandidate],
    contrib: Any,
    parts: tuple[PartData, PartData, PartData],
    cfg: AttributionSection,
    cache: dict,
) -> LocalMap | None:
    """Loop effects beyond the per-log map (:mod:`napas_gpt.gap.local_map`), or None."""
    lm, sig = cfg.local_map, cfg.significance
    if not lm.enabled or not lm.axes:
        return None
    axes = [parse_axis(a, "gap.attribution.local_map.axes") for a in lm.axes]

    def select(
        loop: Sequence[Candidate],
        nl: dict[str, dict[str, float]],
        train: PartData,
        heldout: PartData,
        cache: dict,
    ) -> tuple[list[FittedCandidate], list[dict[str, Any]]]:
        ranking = rank_candidates(loop, nl, train, heldout, sig, cache)
        chosen = forward_select(loop, nl, train, heldout, ranking, sig, cache)
        out, _ = final_fit(chosen, train, heldout, cache)
        return out, [{**s, "stage": "beyond per-log map"} for s in chosen.steps]

    return beyond_local_map(
        candidates,
        single_nl,
        fitted,
        contrib,
        parts,
        select,
        cache,
        axes=axes,
        knot_spacing=float(lm.knot_spacing_m),
    )


def _uncertainty(
    candidates: Sequence[Candidate],
    single_nl: dict[str, dict[str, float]],
    ranking: Ranking,
    selection: Selection,
    verdicts: Verdicts,
    parts: tuple[PartData, PartData, PartData],
    final_res: FloatArray,
    cfg: AttributionSection,
    cache: dict,
) -> dict[str, Any]:
    """Explained-share intervals, selection frequency and confusion pairs (module
    :mod:`napas_gpt.gap.bootstrap`) of the (training, held-out, test) ``parts``."""
    train, heldout, test = parts
    boot, sig = cfg.bootstrap, cfg.significance
    accepted = [c.name for c in selection.candidates]
    runners = [
        r.effect
        for r in ranking.rows
        if r.effect not in accepted and r.kind != GENERIC_KIND and r.significant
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
    noise_var = heldout.noise_floor.whitened_variance(heldout.whitener.noise)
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
