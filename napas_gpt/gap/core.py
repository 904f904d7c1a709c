r"""The diagnosis: where the sim-to-real gap lies, what causes it, how far it shrinks.

:func:`diagnose` runs, for a measured closed-loop log ("real") and optionally a second
log for validation ("held-out"; else a part of the real log, ``split``), named stages:

1. *sim side and gap* (:func:`replay_parts`): re-simulate each log's reference,
   feedforward and coil/metrology pose on the nominal model
   (:mod:`napas_gpt.gap.sim_model`: rigid body, controller, the learned static model as a
   plant term) and take real minus sim as a tracking error and as an equivalent force
   (:mod:`napas_gpt.gap.equivalent_force`);
2. *which* (:func:`napas_gpt.gap.selection.attribute`): fit every candidate on the
   training data, rank them by the share of the *held-out* gap they explain, select
   several by greedy forward selection under a significance rule against a noise floor
   estimated from the data; the answer is an effect name, ``none`` or ``unexplained``;
3. *where* (:func:`localize_real`): by axis, phase, band, space and regressor
   (:mod:`napas_gpt.gap.localize`);
4. *how far* (:func:`shrink`): re-simulate the held-out log with the selected effects
   added and report the gap before and after, per axis, phase and band.

Nothing here reads the twin's ground truth in a log's meta or imports the twin: it runs on
a user's own logs.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from omegaconf import DictConfig

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.data.signals import mask_to_runs
from napas_gpt.errors import NapasError
from napas_gpt.gap.bootstrap import BlockResampler, energy_interval
from napas_gpt.gap.candidates import build_candidates, build_generic
from napas_gpt.gap.config import GapConfig, SplitSection, gap_config
from napas_gpt.gap.detection import axis_limits, detection_limits
from napas_gpt.gap.discrepancy import fit_discrepancy, motion_features
from napas_gpt.gap.equivalent_force import Gap, compute_gap, force_to_gap_domain
from napas_gpt.gap.fit import PartData, part_stats
from napas_gpt.gap.generic_candidates import StaticMapError, finding_rms
from napas_gpt.gap.localize import (
    PHASE_NAMES,
    by_band,
    by_phase,
    derive_phases,
    display_band,
    localization,
)
from napas_gpt.gap.noise import NoiseModel
from napas_gpt.gap.selection import Attribution, attribute
from napas_gpt.gap.signals import Signals, segments_mask, signals_from_log
from napas_gpt.gap.sim_model import SimModel, StaticModel, build_sim_model, check_log, resimulate
from napas_gpt.gap.terms import Candidate

__all__ = [
    "GapReport",
    "LogPart",
    "Parts",
    "diagnose",
    "localize_real",
    "replay_parts",
    "shrink",
]

#: Fewest samples of a valid segment (the shortest Welch window of the noise floor).
MIN_SEGMENT_SAMPLES = 64
#: Alternatives: candidates explaining at least this share of the first selected one's
#: held-out gap, alone.
ALTERNATIVE_SHARE = 0.75


@dataclass
class GapReport:
    """The diagnosis (:meth:`to_dict` is ``gap_report.json``)."""

    top_effect: str
    selected: list[str]
    ranking: list[dict[str, Any]]
    gap_rms_before: dict[str, float]
    gap_rms_after: dict[str, float]
    shrink_pct: float
    localization: dict[str, Any]
    details: dict[str, Any] = field(default_factory=dict)
    # Arrays for figures (not in JSON).
    arrays: dict[str, Any] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "top_effect": self.top_effect,
            "selected": list(self.selected),
            "ranking": self.ranking,
            "gap_rms_before": self.gap_rms_before,
            "gap_rms_after": self.gap_rms_after,
            "shrink_pct": self.shrink_pct,
            "localization": self.localization,
            **self.details,
        }


def _single_threaded_blas() -> contextlib.AbstractContextManager[Any]:
    """One BLAS thread for the many small products of the fits.

    OpenBLAS threads cost more to wake than a (12000 x 16) product takes on a loaded
    machine. threadpoolctl is optional.
    """
    try:
        from threadpoolctl import threadpool_limits  # optional dependency
    except ImportError:  # pragma: no cover - optional
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


# --------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------


def _check_logs(real_log: ClosedLoopLog, heldout_log: ClosedLoopLog | None) -> None:
    for log in (real_log, heldout_log):
        if log is None:
            continue
        if not isinstance(log, ClosedLoopLog):
            raise NapasError(f"diagnose: expected a ClosedLoopLog, got {type(log).__name__}")
        check_log(log)
    if heldout_log is not None and not math.isclose(
        real_log.sample_rate, heldout_log.sample_rate, rel_tol=1e-9
    ):
        raise NapasError(
            f"{heldout_log.source}: sample_rate {heldout_log.sample_rate:g} Hz differs from the "
            f"real log's {real_log.sample_rate:g} Hz"
        )


def _split_index(phase: NDArray[np.int8], fraction: float) -> int:
    """Sample to cut a single log at: the standstill sample nearest the nominal split."""
    n = len(phase)
    nominal = int(round((1.0 - fraction) * n))
    still = np.nonzero(phase == 0)[0]
    if still.size == 0:
        return nominal
    i = int(still[np.argmin(np.abs(still - nominal))])
    # Keep both parts substantial: a standstill far from the nominal cut is not used.
    return i if abs(i - nominal) < 0.15 * n else nominal


def split_mask(
    phase: NDArray[np.int8], fs: float, cfg: SplitSection
) -> tuple[NDArray[np.bool_], dict[str, Any]]:
    """Training-sample mask of a single log held out against itself (``split`` config).

    ``blocks`` (default): consecutive blocks of ``block_s`` seconds, two of every five
    held out (40 %), so both parts see every move and region of the path -- a static
    map fitted on one straight move cannot predict another one. ``tail``: the last
    ``heldout_fraction`` of the log, cut at a standstill (the strictest test, but the
    training part must then cover the held-out part's motions).
    """
    n = len(phase)
    mask = np.ones(n, dtype=bool)
    if cfg.mode == "tail":
        cut = _split_index(phase, float(cfg.heldout_fraction))
        mask[cut:] = False
        return mask, {"mode": "tail", "cut_sample": cut, "cut_time_s": cut / fs}
    if cfg.mode != "blocks":
        raise NapasError(f"gap.split.mode must be 'blocks' or 'tail', got {cfg.mode!r}")
    block = max(int(round(float(cfg.block_s) * fs)), 1)
    index = np.arange(n) // block
    mask = ~np.isin(index % 5, (1, 3))
    return mask, {"mode": "blocks", "block_s": block / fs, "heldout_blocks": "2 of every 5"}


# --------------------------------------------------------------------------------------
# Stage 1: re-simulations and gaps
# --------------------------------------------------------------------------------------


@dataclass
class LogPart:
    """One log with its signals, gap (against the nominal re-simulation) and phases."""

    log: ClosedLoopLog
    signals: Signals
    gap: Gap
    phase: NDArray[np.int8]


@dataclass
class Parts:
    """The real and held-out logs, and the training / held-out parts fitted on."""

    real: LogPart
    held: LogPart
    train: PartData
    heldout: PartData
    split: dict[str, Any]
    min_segment: int
    heldout_given: bool
    #: The part every reported figure comes from (``heldout`` itself without a test split).
    test: PartData | None = None


def _log_part(log: ClosedLoopLog, model: SimModel, cfg: GapConfig) -> LogPart:
    signals = signals_from_log(log, model.masses, cfg.sim.pose_lowpass_hz)
    gap = compute_gap(log, resimulate(log, model, (), signals), model.masses)
    return LogPart(log, signals, gap, derive_phases(signals, float(cfg.localize.settling_time)))


def replay_parts(
    real_log: ClosedLoopLog,
    heldout_log: ClosedLoopLog | None,
    model: SimModel,
    cfg: GapConfig,
) -> Parts:
    """Gaps of the logs against the nominal model, and the training / held-out parts."""
    fs = real_log.sample_rate
    min_seg = max(int(round(float(cfg.min_segment_s) * fs)), MIN_SEGMENT_SAMPLES)
    real = _log_part(real_log, model, cfg)
    if heldout_log is None:
        train_mask, split = split_mask(real.phase, fs, cfg.split)
        held = real
        train_runs = mask_to_runs(real.gap.valid & train_mask, min_seg)
        held_runs = mask_to_runs(real.gap.valid & ~train_mask, min_seg)
    else:
        held = _log_part(heldout_log, model, cfg)
        train_runs = mask_to_runs(real.gap.valid, min_seg)
        held_runs = mask_to_runs(held.gap.valid, min_seg)
        split = {"mode": "second log", "heldout_source": heldout_log.source}
    test_runs: list[tuple[int, int]] = []
    test_block = float(cfg.split.test_block_s)
    if test_block > 0:
        rank_runs, test_runs = alternate_runs(held_runs, int(round(test_block * fs)), min_seg)
        shortest = min(sum(b - a for a, b in r) for r in (rank_runs, test_runs))
        if shortest >= 4 * min_seg:
            held_runs = rank_runs
            split["test"] = f"held-out part in alternating {test_block:g} s blocks: rank / test"
        else:
            test_runs = []
            split["test"] = (
                "held-out part too short to cut into rank and test parts: the reported "
                "figures are on the data that ranked the effects"
            )
    train = PartData("train", real.signals, real.gap.force, train_runs)
    heldout = PartData("heldout", held.signals, held.gap.force, held_runs)
    test = PartData("test", held.signals, held.gap.force, test_runs) if test_runs else heldout
    for part in (train, heldout, test):
        if part.n < 4 * min_seg:
            raise NapasError(
                f"diagnose: the {part.name} part has only {part.n} valid samples "
                f"(need >= {4 * min_seg}); give a longer log or a held-out log"
            )
    return Parts(real, held, train, heldout, split, min_seg, heldout_log is not None, test)


def alternate_runs(
    runs: list[tuple[int, int]], block: int, min_samples: int
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Cut ``runs`` into consecutive ``block``-sample pieces dealt alternately to two parts
    (pieces shorter than ``min_samples`` are dropped)."""
    first: list[tuple[int, int]] = []
    second: list[tuple[int, int]] = []
    k = 0
    for a, b in runs:
        for start in range(a, b, max(block, 1)):
            end = min(start + block, b)
            if end - start >= min_samples:
                (first if k % 2 == 0 else second).append((start, end))
                k += 1
    return first, second


# --------------------------------------------------------------------------------------
# Stage 3: where the gap lies on the real log
# --------------------------------------------------------------------------------------


def localize_real(
    parts: Parts, result: Attribution, cfg: GapConfig
) -> tuple[dict[str, Any], NDArray[np.float64], list[tuple[int, int]]]:
    """Localization of the real log's gap with the data's noise floor; returns the
    localization, the display-band force and the real log's valid segments."""
    real = parts.real
    segments = mask_to_runs(real.gap.valid, parts.min_segment)
    whole = PartData("real", real.signals, real.gap.force, segments)
    whole.prepare(result.noise)
    assert whole.y is not None
    stats = part_stats(whole.y, whole)
    excess_ratio = stats.excess() / np.maximum(stats.noise, 1e-300)
    flags = stats.present(
        float(result.settings["z_critical"]), float(result.settings["gap_excess_min"])
    )
    present = [a for a, p in zip(AXIS_NAMES, flags) if p]
    loc, force_display = localization(
        real.signals,
        real.phase,
        real.gap.error,
        real.gap.force,
        segments,
        result.noise,
        excess_ratio,
        present,
        cfg.localize,
    )
    return loc, force_display, segments


# --------------------------------------------------------------------------------------
# Stage 4: how far the gap shrinks on the held-out log
# --------------------------------------------------------------------------------------


def _rms_axes(x: NDArray[np.float64], segments: list[tuple[int, int]]) -> dict[str, float]:
    mask = segments_mask(segments, len(x))
    return {a: float(np.sqrt(np.nanmean(x[mask, i] ** 2))) for i, a in enumerate(AXIS_NAMES)}


def _display_rms(x: NDArray[np.float64], i: int) -> float:
    column = x[np.isfinite(x[:, i]), i]
    return float(np.sqrt(np.nanmean(column**2)))


@dataclass
class Shrink:
    """The held-out gap before and after adding the selected effects."""

    pct: float
    gap_after: Gap
    detail: dict[str, Any]
    rms_before: dict[str, float]
    rms_after: dict[str, float]
    force_before: NDArray[np.float64]
    force_after: NDArray[np.float64]
    has_after: bool


def _shrink_by(
    held: LogPart,
    gap_after: Gap,
    displayed: tuple[NDArray[np.float64], NDArray[np.float64]],
    segments: list[tuple[int, int]],
    noise: NoiseModel,
    bands: list[float],
) -> dict[str, Any]:
    """Phase and band tables of the held-out gap before and after (``displayed``: the
    display-band forces before and after)."""
    fs = held.log.sample_rate
    out: dict[str, Any] = {"by_phase": {}, "by_band": {}}
    for key, gap, fd in (("before", held.gap, displayed[0]), ("after", gap_after, displayed[1])):
        out["by_phase"][key] = by_phase(held.phase, gap.error, fd, segments)
        out["by_band"][key] = by_band(
            np.nan_to_num(gap.force), np.nan_to_num(gap.error), segments, fs, noise, bands
        )
    return out


def shrink(parts: Parts, result: Attribution, model: SimModel, cfg: GapConfig) -> Shrink:
    """Re-simulate the held-out log with the selected effects; the gap before and after
    (on the test part)."""
    held = parts.held
    segments = (parts.test or parts.heldout).segments
    # Every accepted term: the named effects were fitted jointly with the generic ones.
    terms = [f.effect(held.signals) for f in result.accepted]
    gap_after = held.gap
    if terms:
        trace = resimulate(held.log, model, terms, held.signals)
        gap_after = compute_gap(held.log, trace, model.masses)
    after = PartData("heldout_after", held.signals, gap_after.force, segments)
    after.prepare(result.noise)
    after.floor = result.heldout_noise
    assert after.y is not None
    stats_after = part_stats(after.y, after)
    stats_before = result.heldout_stats
    excess_after = float(max(stats_after.excess().sum(), 0.0))
    # What "100 %" can mean: a remaining gap of 2 sigma of the noise energy is not
    # measurable, so shrinks above this cannot be told apart.
    noise_sd = float(np.sqrt(np.sum(stats_after.noise_std**2)))
    energy = result.heldout_gap_energy
    resolution = 100.0 * (1.0 - math.sqrt(min(2.0 * noise_sd / energy, 1.0)))
    pct = 100.0 * (1.0 - math.sqrt(min(excess_after / energy, 1e6))) if terms else 0.0
    fs, cutoff = held.log.sample_rate, float(cfg.localize.display_lowpass_hz)
    fd_before = display_band(np.nan_to_num(held.gap.force), segments, fs, cutoff)
    fd_after = display_band(np.nan_to_num(gap_after.force), segments, fs, cutoff)
    rms_before = _rms_axes(held.gap.error, segments)
    rms_after = _rms_axes(gap_after.error, segments)
    per_axis = {}
    for i, a in enumerate(AXIS_NAMES):
        eb, ea = float(stats_before.excess()[i]), float(max(stats_after.excess()[i], 0.0))
        per_axis[a] = {
            "error_rms_before": rms_before[a],
            "error_rms_after": rms_after[a],
            "error_shrink_pct": 100.0 * (1.0 - rms_after[a] / rms_before[a])
            if rms_before[a] > 0
            else 0.0,
            "force_rms_before": _display_rms(fd_before, i),
            "force_rms_after": _display_rms(fd_after, i),
            "excess_shrink_pct": 100.0 * (1.0 - math.sqrt(ea / eb)) if eb > 0 and terms else 0.0,
        }
    shrink_ci = None
    boot = cfg.attribution.bootstrap
    test = parts.test or parts.heldout
    if terms and int(boot.n_resamples) > 0 and test.y is not None and after.whitener is not None:
        weights = after.whitener.noise
        axes = [i for i in range(6) if stats_before.excess()[i] > 0]
        shrink_ci = energy_interval(
            BlockResampler.of(after, float(boot.block_s)),
            test.y,
            after.y,
            after.noise_floor.whitened_variance(weights),
            after.noise_floor.whitened_energy_std_per_sample(weights),
            axes,
            float(result.settings["z_critical"]),
            int(boot.n_resamples),
            int(boot.seed) + 2,
        )["shrink_ci"]
    detail = {
        "on": held.log.source + ("" if parts.heldout_given else " (held-out part)"),
        "ci_90": shrink_ci,
        "definition": "100 (1 - sqrt(E_after / E_before)), E = held-out whitened gap energy "
        "above the noise floor (the gap itself, not the sensor noise); E_before is at least "
        "what the selected effects remove in the fit (a gap near the detection limit)",
        "heldout_gap_energy": energy,
        "resolution_pct": resolution if terms else 0.0,
        "heldout_gap_energy_after": excess_after,
        "per_axis": per_axis,
        **_shrink_by(
            held,
            gap_after,
            (fd_before, fd_after),
            segments,
            result.noise,
            [float(b) for b in cfg.localize.bands],
        ),
    }
    return Shrink(
        pct=float(pct),
        gap_after=gap_after,
        detail=detail,
        rms_before=rms_before,
        rms_after=rms_after,
        force_before=fd_before,
        force_after=fd_after,
        has_after=bool(terms),
    )


# --------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------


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
    """Candidates nearly as good as the first selected one, alone: the data do not tell
    them apart well (e.g. a gain error and a frame coupling with a constant pose, both a
    constant z force). Reported, not asserted."""
    if not result.selected:
        return []
    first = next(r for r in result.ranking if r.effect == result.selected[0].name)
    chosen = {f.name for f in result.selected}
    return [
        {"effect": r.effect, "explained_heldout_pct": r.explained_heldout_pct}
        for r in result.ranking
        if r.effect not in chosen
        and r.significant
        and r.explained_heldout_pct >= ALTERNATIVE_SHARE * first.explained_heldout_pct
    ]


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
        mask = segments_mask(part.kept, len(part.signals))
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


def generic_findings(result: Attribution, signals: Signals) -> list[dict[str, Any]]:
    """The generic terms' findings on each axis their verdict lists (the fitted term's rms
    along the real log [N, N m] and its share of the axis' test gap [%])."""
    assert result.verdicts is not None
    fitted = {f.name: f for f in result.accepted}
    out = []
    for axis, v in result.verdicts.per_axis.items():
        a = AXIS_NAMES.index(axis)
        for name in v.generic:
            f = fitted[name]
            cand = f.candidate
            force = cand.basis(signals, f.nonlinear).evaluate(f.theta)[:, a]
            cols = [i for i, ax in enumerate(cand.axis_of_columns()) if ax == a]
            finding = cand.finding(a, f.theta[cols], signals, finding_rms(force))
            finding["share_pct"] = v.shares_pct.get(name, 0.0)
            out.append(finding)
    return out


def _details(
    parts: Parts, result: Attribution, model: SimModel, after: Shrink, cfg: GapConfig
) -> dict[str, Any]:
    stats_before = result.heldout_stats
    per_axis = after.detail["per_axis"]
    verdicts = result.verdicts
    assert verdicts is not None
    return {
        "decision": result.decision,
        "per_axis": {a: v.to_dict() for a, v in verdicts.per_axis.items()},
        "generic_findings": generic_findings(result, parts.real.signals),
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


def _arrays(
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


def diagnose(
    real_log: ClosedLoopLog,
    heldout_log: ClosedLoopLog | None = None,
    config: GapConfig | Mapping[str, Any] | DictConfig | None = None,
    *,
    static_model: StaticModel | None = None,
    candidates: list[Candidate] | None = None,
) -> GapReport:
    """Diagnose the sim-to-real gap of ``real_log`` (module docstring).

    Args:
        real_log: the measured log the candidates are fitted on.
        heldout_log: a second log (another trajectory) to rank and validate on; None
            holds out part of ``real_log`` (``split``).
        config: the ``gap`` config (:class:`~napas_gpt.gap.config.GapConfig`, or a mapping
            of its keys overlaid on its defaults).
        static_model: the learned static disturbance ``w (T x 8) -> F_z (T,)`` [N] as a
            plant term of the sim (overrides ``sim.predictor``).
        candidates: the candidate library (overrides ``config.candidates``).

    Raises:
        NapasError: bad logs (channels, lengths, NaN beyond 50 %, sample rate, controller),
            bad config.
    """
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    cfg = gap_config(config)
    _check_logs(real_log, heldout_log)
    library = candidates if candidates is not None else build_candidates(cfg.candidates)
    library = list(library) + build_generic(cfg.generic)
    model = build_sim_model(cfg.sim, real_log, static_model)
    if heldout_log is not None:
        # The held-out log must match the same sim (controller, rate): checked, not reused.
        build_sim_model(cfg.sim, heldout_log, model.static_model)

    if model.static_model is not None:
        for cand in library:
            if isinstance(cand, StaticMapError):
                cand.attach(model.static_model)
    t0 = time.perf_counter()
    parts = replay_parts(real_log, heldout_log, model, cfg)
    timing["replay_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with _single_threaded_blas():
        result = attribute(library, parts.train, parts.heldout, cfg.attribution, test=parts.test)
    timing["attribution_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    limits = detection_limits(
        library,
        result.single_nonlinear,
        parts.test or parts.heldout,
        float(result.settings["z_critical"]),
    )
    timing["detection_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    loc, force_display_real, real_segments = localize_real(parts, result, cfg)
    timing["localization_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    after = shrink(parts, result, model, cfg)
    timing["resimulation_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    discrepancy_fits = discrepancy(parts, result, int(cfg.attribution.bootstrap.seed))
    timing["discrepancy_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start

    details = _details(parts, result, model, after, cfg)
    unc = result.uncertainty
    details["bootstrap"] = {
        "shrink_ci": after.detail.get("ci_90"),
        "explained_ci": unc.get("explained_ci"),
        "selection_frequency": unc.get("selection_frequency", {}),
        "n_resamples": unc.get("n_resamples", 0),
        "block_s": unc.get("block_s"),
        "level": "90 % (5-95 % percentiles of a moving-block bootstrap of the test part)",
    }
    details["confusion_pairs"] = unc.get("confusion", {}).get("confused", [])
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
    named = [c.name for c in library if c.kind != "generic"]
    details["detection_limits"] = limits
    for axis, limit in axis_limits(limits, named).items():
        entry = details["per_axis"][axis]
        entry["detection_limit"] = limit
        if entry["verdict"] == "none" and limit is not None:
            unit = "N" if axis in ("x", "y", "z") else "N m"
            entry["note"] = f"nothing above {limit:.2g} {unit} rms on {axis}"
    details["timing_s"] = timing
    return GapReport(
        top_effect=result.top_effect,
        selected=[f.name for f in result.selected],
        ranking=[r.to_dict() for r in result.ranking],
        gap_rms_before=after.rms_before,
        gap_rms_after=after.rms_after,
        shrink_pct=after.pct,
        localization=loc,
        details=details,
        arrays=_arrays(parts, after, result.noise, force_display_real, real_segments),
    )
