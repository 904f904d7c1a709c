r"""Greedy forward selection of named effects and generic terms on held-out improvement.

Rules (1)-(3) and the nuisance-model rule of :mod:`napas_gpt.gap.selection`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.gap.config import SignificanceSection
from napas_gpt.gap.fit import (
    CandidateSet,
    LinearFit,
    PartData,
    noise_product_var,
    nonlinear_on_bound,
    predict_blocks,
    search_nonlinear,
)
from napas_gpt.gap.ranking import Ranking, z_score
from napas_gpt.gap.terms import GENERIC_KIND, Candidate, OnAxes, acting_axes

__all__ = ["Selection", "forward_select", "physical_fit"]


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
    search = _Search(train, heldout, ranking, sig, cache)
    out = Selection([], [], [])
    current_pred = np.zeros_like(heldout.y)
    current_ssr = float(ranking.stats_h.ss.sum())
    # No omnibus "is anything left" test here: a candidate's own z-test is far more
    # powerful than the excess-energy test, and it guards against chance fits itself.
    rejected: set[str] = set()
    nl_now = dict(single_nl)
    while len(out.candidates) < int(sig.max_effects):
        retry = _research_nonlinear(candidates, out, nl_now, ranking, train, cache)
        trials = search.trials(candidates, out, nl_now, retry, rejected)
        if not trials:
            break
        best, beat = _versus_nuisance(
            trials, out, ranking.nuisance, single_nl, train, heldout, cache, search.z_crit
        )
        if best is None:
            # The nuisance model explains significantly more than the best named effect:
            # it enters as a block, and named effects are then judged beyond it.
            for c in ranking.nuisance:
                if c not in out.candidates:
                    out.candidates.append(c)
                    out.nonlinear.append(single_nl[c.name])
            current_pred, current_ssr = search.nuisance_step(out, current_pred, current_ssr, beat)
            continue
        c, step, pred, ssr = search.judge(best, beat, out, nl_now, (current_pred, current_ssr))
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


@dataclass
class _Search:
    """The parts, ranking and rules one forward selection works with."""

    train: PartData
    heldout: PartData
    ranking: Ranking
    sig: SignificanceSection
    cache: dict

    def __post_init__(self) -> None:
        self.z_crit = float(self.sig.z_critical)
        self.min_step = float(self.sig.min_step_fraction)
        self.fit_t, self.fit_h = LinearFit(self.train), LinearFit(self.heldout)

    def trials(
        self,
        candidates: Sequence[Candidate],
        out: Selection,
        nl_now: dict[str, dict[str, float]],
        retry: set[str],
        rejected: set[str],
    ) -> dict[bool, tuple]:
        """The best named (key False) and the best generic (key True) next term: each
        remaining candidate fitted on the training part beside the selected ones, scored by
        the held-out residual energy; ``(candidate, ssr, theta, model)``."""
        trials: dict[bool, tuple] = {}
        for c in candidates:
            # (3) a candidate must also explain held-out gap on its own (a named effect:
            # beyond the generic terms): one that only mops up the misfit of an imperfectly
            # modelled effect (negative alone) is not a second effect. A candidate whose
            # nonlinear parameter could not be fitted alone (a delay hidden by a larger
            # effect) is searched again beyond the selected terms and may enter then.
            if c.name in {s.name for s in out.candidates} or c.name in rejected:
                continue
            if not (self.ranking.alone_ok[c.name] or c.name in retry):
                continue
            model = CandidateSet(out.candidates + [c], out.nonlinear + [nl_now[c.name]])
            th, _ = self.fit_t.solve(model.blocks(self.train, self.cache))
            c, model, th = physical_fit(c, model, th, self.fit_t, self.train, self.cache)
            ssr = self.fit_h.evaluate(model.blocks(self.heldout, self.cache), th)
            key = c.kind == GENERIC_KIND
            if key not in trials or ssr < trials[key][1]:
                trials[key] = (c, ssr, th, model)
        return trials

    def nuisance_step(
        self, out: Selection, current_pred: FloatArray, current_ssr: float, beat: dict
    ) -> tuple[FloatArray, float]:
        """The step record of the nuisance block (already in ``out``); returns the held-out
        prediction and residual energy with it."""
        model = CandidateSet(out.candidates, out.nonlinear)
        th, _ = self.fit_t.solve(model.blocks(self.train, self.cache))
        pred = predict_blocks(model.blocks(self.heldout, self.cache), th, self.heldout.n)
        ssr = self.fit_h.evaluate(model.blocks(self.heldout, self.cache), th)
        out.steps.append(
            {
                "candidate": "+".join(c.name for c in self.ranking.nuisance),
                "heldout_gain": current_ssr - ssr,
                "z_score": float(
                    z_score(current_ssr - ssr, noise_product_var(pred - current_pred, self.heldout))
                ),
                "fraction_of_remaining": math.nan,
                "nuisance": True,
                "accepted": True,
                **beat,
            }
        )
        return pred, ssr

    def judge(
        self,
        best: tuple,
        beat: dict[str, Any],
        out: Selection,
        nl_now: dict[str, dict[str, float]],
        current: tuple[FloatArray, float],
    ) -> tuple[Candidate, dict[str, Any], FloatArray, float]:
        """Rules (1)-(2), the axis rule and rule (2') on the step's best term ``best``
        (``beat``: how it compared with the nuisance model), against the held-out prediction
        and residual energy ``current`` of the terms selected so far; returns the term (restricted to its axes where the axis rule took it), the step
        record, and the held-out prediction and residual energy with it."""
        c, ssr, th, model = best
        current_pred, current_ssr = current
        train, heldout, cache, z_crit = self.train, self.heldout, self.cache, self.z_crit
        pred = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
        gain = current_ssr - ssr
        z = z_score(gain, noise_product_var(pred - current_pred, heldout))
        # What is left above the floor cannot be known better than z sigma_E: a step must
        # explain a share of at least that (a remainder "at the floor" is not free).
        n_h = float(self.ranking.stats_h.noise.sum())
        left = max(current_ssr - n_h, z_crit * self.ranking.sigma_h)
        step: dict[str, Any] = {
            "candidate": c.name,
            "heldout_gain": gain,
            "z_score": float(z),
            "fraction_of_remaining": gain / left if left > 0 else math.inf,
            **beat,
        }
        if getattr(c, "zero", ()):
            step["held_at_zero"] = list(c.zero)
        step["accepted"] = bool(z > z_crit and gain >= self.min_step * left and gain > 0)
        if not step["accepted"] and c.kind != GENERIC_KIND:
            axis_step = _axis_step(pred, current_pred, heldout, self.ranking, z_crit, self.min_step)
            if axis_step is not None:
                # Accepted on these axes only: elsewhere its columns would fit another
                # axis' remainder (module docstring of napas_gpt.gap.selection).
                c = OnAxes(c, [AXIS_NAMES.index(a) for a in axis_step["axes"]])
                model = CandidateSet(out.candidates + [c], out.nonlinear + [nl_now[c.name]])
                th, _ = self.fit_t.solve(model.blocks(train, cache))
                c, model, th = physical_fit(c, model, th, self.fit_t, train, cache)
                pred = predict_blocks(model.blocks(heldout, cache), th, heldout.n)
                ssr = self.fit_h.evaluate(model.blocks(heldout, cache), th)
                step.update(axis_step, accepted=True, heldout_gain=current_ssr - ssr)
        two_way = float(self.sig.min_step_two_way)
        # A second effect beside a named one: its share of what is left is small when the
        # first one's misfit is large (a drag of another form beside a lag).
        beside_named = any(s.kind != GENERIC_KIND for s in out.candidates)
        if (
            not step["accepted"]
            and beside_named
            and c.kind != GENERIC_KIND
            and z > z_crit
            and gain >= two_way * left
            and gain > 0
        ):
            floor = float(self.ranking.stats_t.noise.sum())
            reverse = _reverse_step(c, out, (train, heldout), floor, cache)
            step["reverse"] = reverse
            step["accepted"] = bool(
                reverse["z_score"] > z_crit and reverse["fraction_of_remaining"] >= two_way
            )
        return c, step, pred, ssr


def _reverse_step(
    cand: Candidate, sel: Selection, parts: tuple[PartData, PartData], floor: float, cache: dict
) -> dict[str, float]:
    """The step the other way round: the selected terms ``sel`` with and without ``cand``,
    fitted on the held-out part of ``parts = (train, heldout)`` (``cand``'s nonlinear
    parameters searched there), scored on the training part. Returns its gain, z-score and
    share of what is left above the training part's noise energy ``floor``."""
    train, heldout = parts
    assert train.y is not None
    others = CandidateSet(sel.candidates, sel.nonlinear)
    nl: dict[str, float] = {}
    if cand.nonlinear_bounds():
        nl = search_nonlinear(cand, None, others.blocks(heldout, cache), heldout, cache)
    with_c = CandidateSet(sel.candidates + [cand], sel.nonlinear + [nl])
    fit_h, fit_t = LinearFit(heldout), LinearFit(train)
    th0, _ = fit_h.solve(others.blocks(heldout, cache))
    th1, _ = fit_h.solve(with_c.blocks(heldout, cache))
    _, with_c, th1 = physical_fit(cand, with_c, th1, fit_h, heldout, cache)
    b0, b1 = others.blocks(train, cache), with_c.blocks(train, cache)
    ssr0, ssr1 = fit_t.evaluate(b0, th0), fit_t.evaluate(b1, th1)
    pred0, pred1 = predict_blocks(b0, th0, train.n), predict_blocks(b1, th1, train.n)
    gain = ssr0 - ssr1
    z = z_score(gain, noise_product_var(pred1 - pred0, train))
    left = ssr0 - floor
    return {
        "gain": float(gain),
        "z_score": float(z),
        "fraction_of_remaining": float(gain / left) if left > 0 else 0.0,
        **{f"nonlinear_{k}": float(v) for k, v in nl.items()},
    }


def physical_fit(
    cand: Candidate,
    model: CandidateSet,
    theta: FloatArray,
    fit: LinearFit,
    part: PartData,
    cache: dict,
) -> tuple[Candidate, CandidateSet, FloatArray]:
    """``model`` (whose last term is ``cand``) refitted under ``cand``'s sign constraints.

    Active set: while a parameter of :attr:`Candidate.nonnegative` fits negative, it is
    held at 0 (:class:`~napas_gpt.gap.terms.OnAxes` ``zero``) and the model refitted. A
    passive eddy-current damping that fits negative is no damping: what it would fit is
    noise or another misfit that correlates with the velocity (a coloured sensor noise, a
    flexible mode), and with the constraint the candidate must explain the gap with
    physical values or fail its rules. Returns the (possibly restricted) candidate, its
    model and parameters.
    """
    if not cand.nonnegative:
        return cand, model, theta
    names = cand.basis_names(model.nonlinear[-1])
    while True:
        own = theta[len(theta) - len(names) :]
        held = tuple(getattr(cand, "zero", ()))
        negative = [
            n for n, v in zip(names, own) if n in cand.nonnegative and n not in held and v < 0.0
        ]
        if not negative:
            return cand, model, theta
        cand = OnAxes(cand, acting_axes(cand), zero=negative)
        model = CandidateSet(model.candidates[:-1] + [cand], model.nonlinear)
        theta, _ = fit.solve(model.blocks(part, cache))


def _axis_step(
    pred: FloatArray,
    current_pred: FloatArray,
    heldout: PartData,
    ranking: Ranking,
    z_crit: float,
    min_step: float,
) -> dict[str, Any] | None:
    """Rules (1) and (2) of :mod:`napas_gpt.gap.selection` on one axis: the axis where the
    step explains the largest share of what is left there and every axis where it passes
    (``axes``), or None if on none it passes.

    On axis ``a``: ``D_a = SSR_old,a - SSR_new,a`` (held-out, whitened), ``left_a =
    max(SSR_old,a - N_a, z sqrt(2 N_a))`` (the noise energy of ``N_a`` whitened samples has
    variance ``2 N_a``) and the z-test of the prediction change on that axis alone.
    """
    assert heldout.y is not None
    before = np.sum((heldout.y - current_pred) ** 2, axis=0)
    after = np.sum((heldout.y - pred) ** 2, axis=0)
    noise = np.asarray(ranking.stats_h.noise, dtype=np.float64)
    best: dict[str, Any] | None = None
    passed: list[str] = []
    for a in range(heldout.y.shape[1]):
        gain = float(before[a] - after[a])
        left = max(float(before[a] - noise[a]), z_crit * math.sqrt(2.0 * max(noise[a], 0.0)))
        if not (gain > 0 and left > 0 and gain >= min_step * left):
            continue
        change = np.zeros_like(pred)
        change[:, a] = pred[:, a] - current_pred[:, a]
        z = float(z_score(gain, noise_product_var(change, heldout)))
        if not z > z_crit:
            continue
        passed.append(AXIS_NAMES[a])
        if best is None or gain / left > best["axis_fraction_of_remaining"]:
            best = {
                "axis": AXIS_NAMES[a],
                "axis_fraction_of_remaining": gain / left,
                "axis_z_score": z,
            }
    if best is not None:
        best["axes"] = passed
    return best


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
    z = z_score(named[1] - ssr_nuis, noise_product_var(p_nuis - p_named, heldout))
    info = {"versus_nuisance": [c.name for c in left], "z_nuisance_better": float(z)}
    return (None if z > z_crit else named), info
