r"""Stage 4 of the diagnosis: how far the held-out gap shrinks once the terms are added."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.gap.bootstrap import BlockResampler, energy_interval
from napas_gpt.gap.config import GapConfig
from napas_gpt.gap.equivalent_force import Gap, compute_gap
from napas_gpt.gap.fit import PartData, part_stats
from napas_gpt.gap.localize import (
    by_band,
    by_phase,
    display_band,
)
from napas_gpt.gap.noise import NoiseModel
from napas_gpt.gap.parts import LogPart, Parts
from napas_gpt.gap.selection import Attribution
from napas_gpt.gap.signals import segments_mask
from napas_gpt.gap.sim_model import SimModel, resimulate

# --------------------------------------------------------------------------------------
# Stage 4: how far the gap shrinks on the held-out log
# --------------------------------------------------------------------------------------

__all__ = ["Shrink", "shrink"]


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
