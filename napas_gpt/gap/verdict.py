r"""Per-axis verdicts: which terms explain how much of each axis' gap, on the test part.

The forward selection (:mod:`napas_gpt.gap.selection`) picks terms, named effects and
generic terms alike, on the pooled gap of all six axes. Pooling must not hide anything, so
the verdict is given per axis (x, y, z, rx, ry, rz) from the *test* part, which played no
role in the selection:

* the selected terms are refitted on the training part in the order of selection,
  ``M_0 = {} \subset M_1 \subset ... \subset M_K``; term ``k``'s contribution on axis
  ``a`` is the drop of the test residual energy ``g_{k,a} = SSR_{k-1,a} - SSR_{k,a}``
  (whitened), with ``z_{k,a} = g_{k,a} / (2 \sqrt{var(\Delta p_{k,a} \cdot n)})``, the
  statistic of the selection rule restricted to the axis;
* the axis' gap above the noise floor is
  ``E_a = max(SS_a - N_a, \sum_k g_{k,a}, z \sigma_{E,a})``;
* a named effect is *named on axis a* if ``z_{k,a} > z_critical`` and
  ``g_{k,a} >= min_axis_share L_{k,a}``, with ``L_{k,a} = max(SSR_{k-1,a} - N_a,
  z \sigma_{E,a})`` what the earlier terms left of the axis' gap (a second effect next
  to a large first one is judged against what is left, as in the selection); a generic
  term likewise gives a *generic finding*;
* a named effect must also be *identified*: at least one of its linear parameters at
  least :data:`IDENTIFIED_T` (block-robust) standard errors from zero
  (:func:`unidentified_effects`); one that is not stays partial;
* the verdict of axis ``a``: ``effect`` if an effect is named on it and all selected
  terms together explain at least ``min_explained`` of ``E_a``; else ``unexplained`` if a
  gap is present on it (or a term is significant on it); else ``none``.

Derived: ``selected`` lists the named effects with an ``effect`` verdict on some axis (in
the order of selection), ``top_effect`` the one with the largest contribution summed over
axes; with none, ``unexplained`` if any axis is unexplained, else ``none``. Named effects
the selection accepted but that carry no axis are ``partial`` (listed, not asserted).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.gap.fit import (
    CandidateSet,
    LinearFit,
    PartData,
    PartStats,
    noise_product_var,
    predict_blocks,
)
from napas_gpt.gap.terms import GENERIC_KIND, FittedCandidate

FloatArray = NDArray[np.float64]

__all__ = [
    "AxisVerdict",
    "Contributions",
    "Verdicts",
    "axis_verdicts",
    "contributions",
    "unidentified_effects",
]


@dataclass
class Contributions:
    """Per-term, per-axis test-part energy drops ``gain`` (K, 6) and their ``z`` (K, 6)."""

    names: list[str]
    kinds: list[str]
    gain: FloatArray
    z: FloatArray
    ssr_final: FloatArray


def contributions(
    selected: Sequence[FittedCandidate], train: PartData, test: PartData, cache: dict
) -> Contributions:
    """Refit the nested models of the selection order on ``train``; drops on ``test``."""
    assert test.y is not None
    k = len(selected)
    gain = np.zeros((k, 6))
    z = np.zeros((k, 6))
    fit_t = LinearFit(train)
    previous_pred = np.zeros_like(test.y)
    previous_ssr = np.sum(test.y**2, axis=0)
    for i in range(k):
        model = CandidateSet(
            [f.candidate for f in selected[: i + 1]], [dict(f.nonlinear) for f in selected[: i + 1]]
        )
        theta, _ = fit_t.solve(model.blocks(train, cache))
        pred = predict_blocks(model.blocks(test, cache), theta, test.n)
        ssr = np.sum((test.y - pred) ** 2, axis=0)
        gain[i] = previous_ssr - ssr
        delta = pred - previous_pred
        for a in range(6):
            if not np.any(delta[:, a]):
                continue
            only = np.zeros_like(delta)
            only[:, a] = delta[:, a]
            var = noise_product_var(only, test)
            z[i, a] = gain[i, a] / (2.0 * math.sqrt(var)) if var > 0 else 0.0
        previous_pred, previous_ssr = pred, ssr
    return Contributions(
        names=[f.name for f in selected],
        kinds=[f.candidate.kind for f in selected],
        gain=gain,
        z=z,
        ssr_final=previous_ssr,
    )


@dataclass
class AxisVerdict:
    """The verdict of one axis (module docstring); shares in % of the axis' gap ``E_a``."""

    axis: str
    verdict: str
    effects: list[str]
    generic: list[str]
    explained_pct: float
    shares_pct: dict[str, float]
    gap_present: bool
    gap_energy: float
    explained_ci: list[float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "verdict": self.verdict,
            "effects": list(self.effects),
            "generic": list(self.generic),
            "explained_pct": self.explained_pct,
            "explained_ci": self.explained_ci,
            "shares_pct": dict(self.shares_pct),
            "gap_present": self.gap_present,
        }


@dataclass
class Verdicts:
    """Per-axis verdicts and what they derive at the top level."""

    per_axis: dict[str, AxisVerdict]
    selected: list[str]
    partial: list[str]
    generic: list[str]
    top_effect: str
    explained_pct: float
    gap_energy: float
    decision: str
    details: dict[str, Any] = field(default_factory=dict)


def _decision(per_axis: dict[str, AxisVerdict], top: str) -> str:
    parts = []
    for a, v in per_axis.items():
        if v.verdict == "none":
            continue
        named = ", ".join(v.effects) if v.effects else "no library effect"
        generic = f"; generic: {', '.join(v.generic)}" if v.generic else ""
        parts.append(f"{a}: {v.verdict} ({named}{generic}, {v.explained_pct:.0f} % explained)")
    if not parts:
        return "no gap above the noise floor on any axis"
    return f"{top}: " + " | ".join(parts)


#: A named effect is identified if a linear parameter lies this many standard errors from 0.
IDENTIFIED_T = 2.0


def unidentified_effects(fitted: Sequence[FittedCandidate]) -> list[str]:
    """Names of the fitted named effects whose every linear parameter lies within
    :data:`IDENTIFIED_T` standard errors of zero (block-robust errors of the training fit).

    The held-out z-test judges a term against the *noise*; a structured residual that no
    term models (a thermal drift the time polynomial cannot carry over to another log)
    also lowers the held-out energy of whatever correlates with it, with parameters the
    data do not fix (a frame stiffness of 2e4 +- 4e4 N/m). An effect is named only if its
    own parameters are established. One without linear parameters or errors (a delay's
    fixed part) is not judged here.
    """
    out = []
    for f in fitted:
        if f.candidate.kind == GENERIC_KIND or f.theta_std is None or not len(f.theta):
            continue
        std = np.asarray(f.theta_std, dtype=np.float64)
        theta = np.asarray(f.theta, dtype=np.float64)
        free = np.isfinite(std) & (std > 0)
        if np.any(free) and not np.any(np.abs(theta[free]) >= IDENTIFIED_T * std[free]):
            out.append(f.name)
    return out


def _left_before_each_term(
    contrib: Contributions, stats: PartStats, z_critical: float
) -> FloatArray:
    r"""``L_{k,a} = max(SSR_{k-1,a} - N_a, z \sigma_{E,a})`` (K, 6): what was left of each
    axis' gap when term ``k`` entered (the axis' gap minus the earlier terms)."""
    before = stats.ss[None, :] - np.vstack([np.zeros(6), np.cumsum(contrib.gain, axis=0)[:-1]])
    return np.maximum(before - stats.noise[None, :], z_critical * stats.noise_std[None, :])


def _top_level(
    contrib: Contributions, per_axis: dict[str, AxisVerdict], gains: FloatArray, energy: FloatArray
) -> Verdicts:
    """What the per-axis verdicts derive at the top level (module docstring); ``gains``:
    the contributions clipped at 0, ``energy``: each axis' gap ``E_a``."""
    named = {e for v in per_axis.values() for e in v.effects}
    selected = [n for n in contrib.names if n in named]
    partial = [
        n for n, k in zip(contrib.names, contrib.kinds) if k != GENERIC_KIND and n not in named
    ]
    generic = [n for n, k in zip(contrib.names, contrib.kinds) if k == GENERIC_KIND]
    if selected:
        top = max(selected, key=lambda n: float(gains[contrib.names.index(n)].sum()))
    elif any(v.verdict == "unexplained" for v in per_axis.values()):
        top = "unexplained"
    else:
        top = "none"
    # Pooled over the axes that have something to explain (an axis with neither a gap nor
    # a term would only add its z sigma floor to the denominator).
    judged = [a for a, axis in enumerate(AXIS_NAMES) if per_axis[axis].verdict != "none"]
    total_energy = max(float(sum(energy[a] for a in judged)), 1e-300)
    return Verdicts(
        per_axis=per_axis,
        selected=selected,
        partial=partial,
        generic=generic,
        top_effect=top,
        explained_pct=float(100.0 * sum(gains[:, a].sum() for a in judged) / total_energy),
        gap_energy=total_energy,
        decision=_decision(per_axis, top),
    )


def axis_verdicts(
    contrib: Contributions,
    stats: PartStats,
    *,
    z_critical: float,
    gap_excess_min: float,
    min_axis_share: float,
    min_explained: float,
    unidentified: Sequence[str] = (),
    off_axes: Mapping[str, Sequence[str]] | None = None,
) -> Verdicts:
    """The per-axis verdicts of the module docstring from the test-part contributions;
    the named effects in ``unidentified`` (:func:`unidentified_effects`) are partial, and
    those in ``off_axes`` (name -> axis names) are not named on those axes."""
    off_axes = off_axes or {}
    present = stats.present(z_critical, gap_excess_min)
    gains = np.maximum(contrib.gain, 0.0)
    energy = np.maximum.reduce(
        [stats.excess(), gains.sum(axis=0), z_critical * stats.noise_std, np.full(6, 1e-300)]
    )
    left = _left_before_each_term(contrib, stats, z_critical)
    per_axis: dict[str, AxisVerdict] = {}
    for a, axis in enumerate(AXIS_NAMES):
        significant = [
            i
            for i in range(len(contrib.names))
            if contrib.z[i, a] > z_critical and contrib.gain[i, a] >= min_axis_share * left[i, a]
        ]
        effects = [
            contrib.names[i]
            for i in significant
            if contrib.kinds[i] != GENERIC_KIND
            and contrib.names[i] not in unidentified
            and axis not in off_axes.get(contrib.names[i], ())
        ]
        explained = float(gains[:, a].sum() / energy[a])
        if effects and explained >= min_explained:
            verdict = "effect"
        elif present[a] or significant:
            verdict = "unexplained"
        else:
            verdict = "none"
        per_axis[axis] = AxisVerdict(
            axis=axis,
            verdict=verdict,
            effects=effects if verdict == "effect" else [],
            generic=[contrib.names[i] for i in significant if contrib.kinds[i] == GENERIC_KIND],
            explained_pct=100.0 * explained,
            shares_pct={
                n: float(100.0 * gains[i, a] / energy[a])
                for i, n in enumerate(contrib.names)
                if gains[i, a] > 0
            },
            gap_present=bool(present[a]),
            gap_energy=float(energy[a]),
        )
    return _top_level(contrib, per_axis, gains, energy)
