r"""The report's details: the data, the decision, the findings, the discrepancy model."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.data.signals import runs_to_mask
from napas_gpt.gap.config import GapConfig
from napas_gpt.gap.detection import axis_limits
from napas_gpt.gap.discrepancy import fit_discrepancy, motion_features
from napas_gpt.gap.equivalent_force import Gap, force_to_gap_domain
from napas_gpt.gap.fit import PartData
from napas_gpt.gap.generic_candidates import finding_rms
from napas_gpt.gap.local_map import LOCAL_MAP_NAME
from napas_gpt.gap.localize import (
    PHASE_NAMES,
)
from napas_gpt.gap.noise import NoiseModel
from napas_gpt.gap.parts import Parts
from napas_gpt.gap.payload import payload_weight_finding
from napas_gpt.gap.selection import Attribution
from napas_gpt.gap.shrink import Shrink
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.sim_model import SimModel
from napas_gpt.gap.terms import GENERIC_KIND, Candidate
from napas_gpt.gap.verdict import Verdicts

__all__ = ["add_uncertainty", "discrepancy", "generic_findings", "report_arrays", "report_details"]

#: Alternatives: candidates explaining at least this share of the first selected one's
#: held-out gap, alone.
ALTERNATIVE_SHARE = 0.75


def _nan_report(log: ClosedLoopLog, gap: Gap) -> dict[str, Any]:
    segs = gap.nan_segments
    bad = int(sum(b - a for a, b in segs))
    return {
        "source": log.source,
        "samples": len(log),
        "sample_rate": log.sample_rate,
        "duration_s": len(log) / log.sample_rate,
        "nan_segments": [[int(a), int(b)] for a, b in segs],
        "nan_samples": bad,
        "excluded_samples": int(len(log) - gap.valid.sum()),
        "excluded_fraction": float(1.0 - gap.valid.mean()),
        "handling": "NaN samples (any channel) and the 2-sample D2/A stencil after them are "
        "excluded from every statistic and fit; the sim is fed the last valid input "
        "across a dropout; nothing is interpolated into the results",
    }


def _alternatives(result: Attribution) -> list[dict[str, Any]]:
    """Candidates nearly as good alone as the first selected one on an axis where it is
    named: the data do not tell them apart well there (e.g. a gain error and a frame
    coupling with a constant pose, both a constant z force). Compared per axis, because a
    pooled share weights the axes by their gap energy and would set an effect on x beside
    a term on z. Reported, not asserted."""
    if not result.selected:
        return []
    first = next(r for r in result.ranking if r.effect == result.selected[0].name)
    verdicts = result.verdicts
    axes = [
        a for a, v in (verdicts.per_axis.items() if verdicts else []) if first.effect in v.effects
    ] or list(first.per_axis_explained_pct)
    chosen = {f.name for f in result.selected}
    out = []
    for r in result.ranking:
        if r.effect in chosen or not r.significant:
            continue
        close = [
            a
            for a in axes
            if first.per_axis_explained_pct.get(a, 0.0) > 0
            and r.per_axis_explained_pct.get(a, 0.0)
            >= ALTERNATIVE_SHARE * first.per_axis_explained_pct[a]
        ]
        if close:
            a = max(close, key=lambda x: r.per_axis_explained_pct[x])
            out.append(
                {
                    "effect": r.effect,
                    "explained_heldout_pct": r.per_axis_explained_pct[a],
                    "axis": a,
                    "first_explained_pct": first.per_axis_explained_pct[a],
                }
            )
    return out


def _remaining_force(part: PartData, fitted: list[Any]) -> NDArray[np.float64]:
    """The part's equivalent-force gap minus every accepted term (T x 6) [N, N m]."""
    sig = part.signals
    out = np.where(np.isfinite(part.target), part.target, 0.0).copy()
    for f in fitted:
        term = f.candidate.basis(sig, f.nonlinear).evaluate(f.theta)
        out -= np.nan_to_num(force_to_gap_domain(term, f.candidate.enters, sig.masses, sig.ts))
    return out


def discrepancy(parts: Parts, result: Attribution, seed: int = 0) -> dict[str, Any]:
    """A GP of what stays unexplained on each ``unexplained`` axis, over the motion signals
    (:mod:`napas_gpt.gap.discrepancy`): fitted on the training part, scored on the test
    part; ``{axis: {relevance, explained_pct, ...}}``."""
    assert result.verdicts is not None
    test = parts.test or parts.heldout
    out: dict[str, Any] = {}
    axes = [a for a, v in result.verdicts.per_axis.items() if v.verdict == "unexplained"]
    if not axes:
        return out
    rows = {}
    for part in (parts.train, test):
        features, names = motion_features(part.signals)
        mask = runs_to_mask(part.kept, len(part.signals))
        rows[part.name] = (features[mask], _remaining_force(part, result.accepted)[mask])
    (f_tr, r_tr), (f_te, r_te) = rows[parts.train.name], rows[test.name]
    for axis in axes:
        a = AXIS_NAMES.index(axis)
        fit = fit_discrepancy(f_tr, r_tr[:, a], f_te, r_te[:, a], names, axis=axis, seed=seed)
        out[axis] = fit.to_dict()
    return out


def _effects_share(verdicts: Any) -> float:
    """Share (%) of the test gap that the named effects alone explain (what the shrink,
    which adds only them, can reach: shrink ~ 100 (1 - sqrt(1 - share/100)))."""
    total = sum(
        v.shares_pct.get(n, 0.0) * v.gap_energy
        for v in verdicts.per_axis.values()
        for n in verdicts.selected
    )
    return float(total / verdicts.gap_energy) if verdicts.gap_energy > 0 else 0.0


def generic_findings(
    result: Attribution, signals: Signals, gravity: float | None = None
) -> list[dict[str, Any]]:
    """The generic terms' findings on each axis their verdict lists (the fitted term's rms
    along the real log [N, N m] and its share of the axis' test gap [%]); with ``gravity``
    [m/s^2] also the payload's weight check of the z constant force
    (:mod:`napas_gpt.gap.payload`)."""
    assert result.verdicts is not None
    fitted = {f.name: f for f in result.accepted}
    out = []
    for axis, v in result.verdicts.per_axis.items():
        a = AXIS_NAMES.index(axis)
        for name in v.generic:
            if name == LOCAL_MAP_NAME:
                out.append(_local_map_finding(axis, result, v.shares_pct.get(name, 0.0)))
                continue
            f = fitted[name]
            cand = f.candidate
            force = cand.basis(signals, f.nonlinear).evaluate(f.theta)[:, a]
            cols = [i for i, ax in enumerate(cand.axis_of_columns()) if ax == a]
            finding = cand.finding(a, f.theta[cols], signals, finding_rms(force))
            finding["share_pct"] = v.shares_pct.get(name, 0.0)
            out.append(finding)
    weight = None if gravity is None else payload_weight_finding(out, signals.masses[2], gravity)
    return out + ([weight] if weight is not None else [])


def _local_map_finding(axis: str, result: Attribution, share: float) -> dict[str, Any]:
    """The per-log map term's finding (stage 2, :mod:`napas_gpt.gap.local_map`)."""
    info = result.local_map.get(axis, {})
    rms = float(info.get("force_rms", float("nan")))
    unit = "N" if AXIS_NAMES.index(axis) < 3 else "N m"
    return {
        "term": LOCAL_MAP_NAME,
        "axis": axis,
        "text": f"learned static map error on {axis}, {rms:.3g} {unit} rms along the test "
        "log (fitted per log: it does not transfer between the paths)",
        "force_rms": rms,
        "share_pct": share,
        "columns": info.get("columns"),
    }


def _per_axis(verdicts: Verdicts) -> dict[str, dict[str, Any]]:
    """The per-axis verdicts, each with ``gap_share_pct``: its share of the gap energy that
    the pooled figures are weighted by (the axes whose verdict is not ``none``)."""
    # A list, in axis order: a set would sum in hash order, which changes between processes.
    pooled = [a for a, v in verdicts.per_axis.items() if v.verdict != "none"]
    total = max(sum(verdicts.per_axis[a].gap_energy for a in pooled), 1e-300)
    return {
        a: v.to_dict() | {"gap_share_pct": 100.0 * v.gap_energy / total if a in pooled else 0.0}
        for a, v in verdicts.per_axis.items()
    }


def report_details(
    parts: Parts, result: Attribution, model: SimModel, after: Shrink, cfg: GapConfig
) -> dict[str, Any]:
    stats_before = result.heldout_stats
    per_axis = after.detail["per_axis"]
    verdicts = result.verdicts
    assert verdicts is not None
    return {
        "decision": result.decision,
        "per_axis": _per_axis(verdicts),
        "generic_findings": generic_findings(result, parts.real.signals, model.gravity),
        "partial_effects": list(verdicts.partial),
        "effects_explained_pct": _effects_share(verdicts),
        "alternatives": _alternatives(result),
        "display_lowpass_hz": float(cfg.localize.display_lowpass_hz),
        "explained_heldout_pct": result.explained_pct,
        "partial": [{"effect": f.name, "params": f.parameters()} for f in result.partial],
        "selected_params": {f.name: f.parameters() for f in result.selected},
        # Standard errors of the linear parameters (training fit; the larger of the
        # classical and a block-robust estimate); a value within ~2 of them is not
        # identified by these logs.
        "selected_params_std": {f.name: f.parameter_std() for f in result.selected},
        "selection_steps": result.steps,
        # Stage 2's per-log map term on each axis (napas_gpt.gap.local_map): its rms along
        # the test log [N] (mean removed) and its number of columns.
        "local_map": result.local_map,
        "gap_present_axes": result.gap_present_axes,
        "significance": {
            **result.settings,
            "rule": "held-out improvement > z_critical x its noise-only std and >= "
            "min_step_fraction of the remaining held-out gap above the noise floor; "
            "'unexplained' if the selected effects explain < min_explained of it",
            "heldout_gap_energy": float(stats_before.ss.sum()),
            "heldout_noise_energy": float(stats_before.noise.sum()),
        },
        "noise_floor": result.noise.to_dict(),
        "noise_floor_heldout": result.heldout_noise.to_dict(),
        "gap_force_rms_before": {a: per_axis[a]["force_rms_before"] for a in AXIS_NAMES},
        "gap_force_rms_after": {a: per_axis[a]["force_rms_after"] for a in AXIS_NAMES},
        "shrink": after.detail,
        "data": {
            "real": _nan_report(parts.real.log, parts.real.gap),
            "heldout": _nan_report(parts.held.log, parts.held.gap) if parts.heldout_given else None,
            "split": parts.split,
            "train_samples": parts.train.n,
            "heldout_samples": parts.heldout.n,
            "test_samples": (parts.test or parts.heldout).n,
        },
        "sim": {
            "engine": "napas_gpt.sim replay (lifted closed loop, fitted candidates as plug-ins)",
            "static_model": model.static_name,
            "controller": {
                "bandwidth_hz": model.controller.axes[0].bandwidth_hz,
                "fs": model.controller.fs,
                "masses": list(model.controller.masses),
            },
            "notes": model.notes,
        },
        "units": {
            "gap_rms": "tracking-error gap e_real - e_sim, m (x, y, z) / rad (rx, ry, rz)",
            "force": "equivalent disturbance force, N / N m",
        },
    }


def add_uncertainty(
    details: dict[str, Any],
    result: Attribution,
    after: Shrink,
    discrepancy_fits: dict[str, Any],
    limits: dict[str, Any],
    library: Sequence[Candidate],
) -> None:
    """The uncertainty and identifiability keys of ``details`` (in place): ``bootstrap`` (CIs and selection frequency),
    ``confusion_pairs`` (confounded signatures, and the candidates the per-log map and offset
    absorb), ``discrepancy``, ``signature_correlation``, ``detection_limits``, and per axis
    ``explained_ci``, ``detection_limit`` and, on a ``none`` axis, the limit as a note."""
    unc = result.uncertainty
    details["bootstrap"] = {
        "shrink_ci": after.detail.get("ci_90"),
        "explained_ci": unc.get("explained_ci"),
        "selection_frequency": unc.get("selection_frequency", {}),
        "n_resamples": unc.get("n_resamples", 0),
        "block_s": unc.get("block_s"),
        "level": "90 % (5-95 % percentiles of a moving-block bootstrap of the test part)",
    }
    details["confusion_pairs"] = unc.get("confusion", {}).get("confused", []) + [
        {
            # The share of its signature that survives the per-log nuisance is 1 - R^2 of
            # its regression on it: the correlation with the nuisance is sqrt(R^2).
            "a": s["candidate"],
            "b": "static_map_per_log+offset",
            "correlation": math.sqrt(max(0.0, 1.0 - float(s["surviving_share"]))),
            "nuisance": True,
        }
        for s in result.steps
        if "surviving_share" in s
    ]
    details["discrepancy"] = {
        "relevance": {a: d["relevance"] for a, d in discrepancy_fits.items()},
        "explained_pct": {a: d["explained_pct"] for a, d in discrepancy_fits.items()},
        "fits": discrepancy_fits,
        "model": "gpytorch exact GP, ARD RBF over the motion signals, per unexplained axis; "
        "fitted on the training part, explained % on the test part",
    }
    details["signature_correlation"] = unc.get("confusion", {})
    for axis, ci in unc.get("per_axis_explained_ci", {}).items():
        details["per_axis"][axis]["explained_ci"] = ci
    named = [c.name for c in library if c.kind != GENERIC_KIND]
    confounded = _mark_confounded(limits, details["confusion_pairs"], list(result.local_map))
    details["detection_limits"] = limits
    for axis, limit in axis_limits(limits, named).items():
        entry = details["per_axis"][axis]
        entry["detection_limit"] = limit
        if entry["verdict"] == "none" and limit is not None:
            unit = "N" if axis in ("x", "y", "z") else "N m"
            entry["note"] = f"nothing above {limit:.2g} {unit} rms on {axis}"
            if confounded.get(axis):
                entry["note"] += (
                    f", but {', '.join(confounded[axis])} cannot be told from the per-log map "
                    "and offset at any size"
                )


def _mark_confounded(
    limits: dict[str, Any], pairs: Sequence[dict[str, Any]], map_axes: Sequence[str]
) -> dict[str, list[str]]:
    """Mark (in place) the detection limits of the candidates the per-log map and offset
    absorb (``nuisance`` pairs) on the map's axes with ``confounded_with``: their limit is
    what a log without a map error could show, not what this one can; per axis, their names."""
    out: dict[str, list[str]] = {}
    for pair in pairs:
        if not pair.get("nuisance"):
            continue
        for axis in map_axes:
            entry = limits.get(pair["a"], {}).get(axis)
            if entry is not None:
                entry["confounded_with"] = pair["b"]
                out.setdefault(axis, []).append(pair["a"])
    return out


def report_arrays(
    parts: Parts,
    after: Shrink,
    noise: NoiseModel,
    force_display_real: NDArray[np.float64],
    real_segments: list[tuple[int, int]],
) -> dict[str, Any]:
    real, held = parts.real, parts.held
    return {
        "t_real": real.log.t,
        "phase_real": real.phase,
        "error_real": real.gap.error,
        "force_display_real": force_display_real,
        "force_real": real.gap.force,
        "segments_real": real_segments,
        "t_held": held.log.t,
        "phase_held": held.phase,
        "held_segments": (parts.test or parts.heldout).segments,
        "error_held_before": held.gap.error,
        "error_held_after": after.gap_after.error,
        "force_held_before": after.force_before,
        "force_held_after": after.force_after,
        "noise": noise,
        "fs": real.log.sample_rate,
        "phase_names": PHASE_NAMES,
        "has_after": after.has_after,
    }
