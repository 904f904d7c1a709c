r"""Stage 4 of the diagnosis: how far the held-out gap shrinks once the terms are added."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.signals import runs_to_mask
from napas_gpt.errors import LoopDiverged
from napas_gpt.gap.bootstrap import BlockResampler, energy_interval
from napas_gpt.gap.config import BootstrapSection, GapConfig
from napas_gpt.gap.equivalent_force import Gap, compute_gap
from napas_gpt.gap.fit import PartData, PartStats, part_stats
from napas_gpt.gap.localize import (
    by_band,
    by_phase,
    display_band,
)
from napas_gpt.gap.noise import NoiseModel
from napas_gpt.gap.parts import LogPart, Parts
from napas_gpt.gap.selection import Attribution
from napas_gpt.gap.sim_model import SimModel, resimulate
from napas_gpt.gap.terms import GENERIC_KIND, FittedCandidate, OnAxes, acting_axes

__all__ = ["Shrink", "shrink"]


def _rms_axes(x: NDArray[np.float64], segments: list[tuple[int, int]]) -> dict[str, float]:
    mask = runs_to_mask(segments, len(x))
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
    #: Named effect -> the axes it was taken off because the sim's loop diverges with it.
    dropped: dict[str, list[str]] = field(default_factory=dict)
    #: Named effect -> the axes it was taken off because the re-simulated gap grows with it.
    runaway: dict[str, list[str]] = field(default_factory=dict)
    #: The accepted terms as re-simulated (restricted where ``dropped`` says).
    accepted: list[FittedCandidate] = field(default_factory=list)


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


#: A named effect with which the re-simulated gap's rms above the noise floor on an axis
#: grows to more than this many times the gap without any term is taken off that axis:
#: the machine flew this log, and a fitted term that makes the sim's closed loop disagree
#: with it more than no term at all is a fit to the loop's own response, not a force (a
#: z gain error of -90 % that "explains" what the integrator holds, through f_fb).
RUNAWAY_GROWTH = 2.0


def _runaway_axes(
    held: LogPart,
    gap_after: Gap,
    segments: list[tuple[int, int]],
    result: Attribution,
    before: PartStats,
) -> list[int]:
    """Axes whose re-simulated excess energy (test part) exceeds ``RUNAWAY_GROWTH**2`` times
    the excess without any term (``before``) by more than ``z_critical`` of the noise
    energy's std."""
    _, after = _whitened_after(held, gap_after, segments, result)
    z = float(result.settings["z_critical"])
    limit = RUNAWAY_GROWTH**2 * np.maximum(before.excess(), 0.0) + z * before.noise_std
    return [a for a in range(len(AXIS_NAMES)) if after.excess()[a] > limit[a]]


def _take_off(
    accepted: list[FittedCandidate], axes: list[int], signals: Any, record: dict[str, list[str]]
) -> bool:
    """Take the last selected named effect acting on ``axes`` off them (in place, noted in
    ``record``: effect -> axis names); False if no named effect acts there."""
    i = _last_named_on(accepted, axes)
    if i is None:
        return False
    f = accepted[i]
    keep = [a for a in acting_axes(f.candidate) if a not in axes]
    record.setdefault(f.name, []).extend(
        AXIS_NAMES[a] for a in acting_axes(f.candidate) if a in axes
    )
    if keep:
        accepted[i] = _restricted(f, keep, signals)
    else:
        del accepted[i]
    return True


@dataclass
class _Resimulated:
    gap: Gap
    terms: list[Any]
    #: Named effect -> axes taken off because the loop diverges with it there.
    diverging: dict[str, list[str]]
    #: Named effect -> axes taken off because the gap grows with it there (RUNAWAY_GROWTH).
    runaway: dict[str, list[str]]
    #: Why the shrink is not computable (the loop diverges with no named effect left).
    diverged: str | None
    accepted: list[FittedCandidate]


def _resimulate_stable(
    held: LogPart,
    result: Attribution,
    model: SimModel,
    segments: list[tuple[int, int]] | None = None,
) -> _Resimulated:
    """The held-out gap re-simulated with the accepted terms.

    The machine ran stably, so fitted terms with which the sim's closed loop diverges are
    no model of it (a z damping of 5e4 N s/m fitted to the tracking-error motion that the
    map's error itself causes); nor are terms with which the re-simulated gap on an axis
    grows far beyond the gap without any term (:data:`RUNAWAY_GROWTH`, on the test
    ``segments``; None: not checked). On those axes the named effects are taken off, the
    last selected first, until neither happens; if the loop still diverges with none
    there, the shrink is not computable (``diverged`` says why, ``terms`` is empty). The
    diagnosis then attributes again without a run-away effect
    (:mod:`napas_gpt.gap.core`), so the terms fitted beside it are refitted too.
    """
    accepted = list(result.accepted)
    diverging: dict[str, list[str]] = {}
    runaway: dict[str, list[str]] = {}
    before = _whitened_after(held, held.gap, segments, result)[1] if segments else None
    for _ in range(len(accepted) * len(AXIS_NAMES) + 1):
        terms = [f.effect(held.signals) for f in accepted]
        try:
            trace = resimulate(held.log, model, terms, held.signals)
        except LoopDiverged as exc:
            axes = [AXIS_NAMES.index(a) for a in exc.axes]
            if not _take_off(accepted, axes, held.signals, diverging):
                return _Resimulated(held.gap, [], diverging, runaway, str(exc), accepted)
            continue
        gap = compute_gap(held.log, trace, model.masses)
        grown = (
            _runaway_axes(held, gap, segments, result, before)
            if terms and segments and before is not None
            else []
        )
        if grown and _take_off(accepted, grown, held.signals, runaway):
            continue
        return _Resimulated(gap, terms, diverging, runaway, None, accepted)
    return _Resimulated(held.gap, [], diverging, runaway, None, accepted)


def _restricted(f: FittedCandidate, axes: list[int], signals: Any) -> FittedCandidate:
    """``f`` acting on ``axes`` only, its parameters of the columns that vanish there set
    to 0 (so the report and the compensation do not carry them)."""
    cand = OnAxes(f.candidate, axes)
    columns = np.asarray(cand.basis(signals, f.nonlinear).columns)
    live = np.any(columns.reshape(-1, columns.shape[-1]) != 0.0, axis=0)
    theta = np.where(live, f.theta, 0.0)
    std = None if f.theta_std is None else np.where(live, f.theta_std, np.inf)
    return FittedCandidate(cand, theta, f.nonlinear, std)


def _last_named_on(accepted: list[FittedCandidate], axes: list[int]) -> int | None:
    """Index of the last accepted named effect that acts on one of ``axes``, or None."""
    for i in range(len(accepted) - 1, -1, -1):
        f = accepted[i]
        if f.candidate.kind != GENERIC_KIND and set(acting_axes(f.candidate)) & set(axes):
            return i
    return None


def _whitened_after(
    held: LogPart, gap_after: Gap, segments: list[tuple[int, int]], result: Attribution
) -> tuple[PartData, PartStats]:
    """The re-simulated held-out gap as a part, whitened like the held-out one and with its
    noise floor (the same log's sensor noise), and its energies."""
    after = PartData("heldout_after", held.signals, gap_after.force, segments)
    after.prepare(result.noise)
    after.floor = result.heldout_noise
    assert after.y is not None
    return after, part_stats(after.y, after)


def _per_axis_shrink(
    energies: tuple[PartStats, PartStats],
    rms: tuple[dict[str, float], dict[str, float]],
    displayed: tuple[NDArray[np.float64], NDArray[np.float64]],
    has_after: bool,
) -> dict[str, dict[str, float]]:
    """Per axis, before and after: the tracking-error gap rms [m, rad], the display-band
    equivalent force rms [N, N m], and the shrinks (%) of the error rms and of the excess
    energy ``100 (1 - sqrt(E_after,a / E_before,a))``."""
    out = {}
    for i, a in enumerate(AXIS_NAMES):
        eb, ea = float(energies[0].excess()[i]), float(max(energies[1].excess()[i], 0.0))
        rb, ra = rms[0][a], rms[1][a]
        out[a] = {
            "error_rms_before": rb,
            "error_rms_after": ra,
            "error_shrink_pct": 100.0 * (1.0 - ra / rb) if rb > 0 else 0.0,
            "force_rms_before": _display_rms(displayed[0], i),
            "force_rms_after": _display_rms(displayed[1], i),
            "excess_shrink_pct": 100.0 * (1.0 - math.sqrt(ea / eb))
            if eb > 0 and has_after
            else 0.0,
        }
    return out


def _shrink_interval(
    test: PartData, after: PartData, result: Attribution, boot: BootstrapSection, has_after: bool
) -> list[float] | None:
    """Block-bootstrap 90 % interval of the shrink on the test part, over the axes with a
    gap (:func:`~napas_gpt.gap.bootstrap.energy_interval`); None without terms or draws."""
    if not has_after or int(boot.n_resamples) <= 0 or test.y is None or after.whitener is None:
        return None
    assert after.y is not None
    weights = after.whitener.noise
    return energy_interval(
        BlockResampler.of(after, float(boot.block_s)),
        test.y,
        after.y,
        after.noise_floor.whitened_variance(weights),
        after.noise_floor.whitened_energy_std_per_sample(weights),
        [i for i in range(6) if result.heldout_stats.excess()[i] > 0],
        float(result.settings["z_critical"]),
        int(boot.n_resamples),
        int(boot.seed) + 2,
    )["shrink_ci"]


def shrink(parts: Parts, result: Attribution, model: SimModel, cfg: GapConfig) -> Shrink:
    """Re-simulate the held-out log with the selected effects; the gap before and after
    (on the test part)."""
    held, test = parts.held, parts.test or parts.heldout
    # Every accepted term: the named effects were fitted jointly with the generic ones.
    resim = _resimulate_stable(held, result, model, test.segments)
    gap_after, terms, dropped, diverged = resim.gap, resim.terms, resim.diverging, resim.diverged
    accepted = resim.accepted
    after, stats_after = _whitened_after(held, gap_after, test.segments, result)
    excess_after = float(max(stats_after.excess().sum(), 0.0))
    # What "100 %" can mean: a remaining gap of 2 sigma of the noise energy is not
    # measurable, so shrinks above this cannot be told apart.
    noise_sd = float(np.sqrt(np.sum(stats_after.noise_std**2)))
    energy = result.heldout_gap_energy
    resolution = 100.0 * (1.0 - math.sqrt(min(2.0 * noise_sd / energy, 1.0)))
    pct = 100.0 * (1.0 - math.sqrt(min(excess_after / energy, 1e6))) if terms else 0.0
    if diverged is not None:
        pct = math.nan
    fs, cutoff = held.log.sample_rate, float(cfg.localize.display_lowpass_hz)
    fd_before = display_band(np.nan_to_num(held.gap.force), test.segments, fs, cutoff)
    fd_after = display_band(np.nan_to_num(gap_after.force), test.segments, fs, cutoff)
    rms_before = _rms_axes(held.gap.error, test.segments)
    rms_after = _rms_axes(gap_after.error, test.segments)
    detail = {
        "on": held.log.source + ("" if parts.heldout_given else " (held-out part)"),
        "ci_90": _shrink_interval(test, after, result, cfg.attribution.bootstrap, bool(terms)),
        "definition": "100 (1 - sqrt(E_after / E_before)), E = held-out whitened gap energy "
        "above the noise floor (the gap itself, not the sensor noise); E_before is at least "
        "what the selected effects remove in the fit (a gap near the detection limit)",
        "heldout_gap_energy": energy,
        "resolution_pct": resolution if terms else 0.0,
        "heldout_gap_energy_after": excess_after,
        "not_computable": diverged,
        "dropped_unstable": dropped,
        "dropped_runaway": resim.runaway,
        "per_axis": _per_axis_shrink(
            (result.heldout_stats, stats_after),
            (rms_before, rms_after),
            (fd_before, fd_after),
            bool(terms),
        ),
        **_shrink_by(
            held,
            gap_after,
            (fd_before, fd_after),
            test.segments,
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
        dropped=dropped,
        runaway=resim.runaway,
        accepted=accepted,
    )
