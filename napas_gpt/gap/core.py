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

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from omegaconf import DictConfig

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.data.signals import mask_to_runs
from napas_gpt.errors import NapasError
from napas_gpt.gap.candidates import build_candidates, build_generic
from napas_gpt.gap.config import GapConfig, gap_config
from napas_gpt.gap.controller_id import single_threaded_blas
from napas_gpt.gap.details import add_uncertainty, discrepancy, report_arrays, report_details
from napas_gpt.gap.detection import detection_limits
from napas_gpt.gap.fit import PartData, part_stats
from napas_gpt.gap.generic_candidates import StaticMapError
from napas_gpt.gap.localize import (
    localization,
)
from napas_gpt.gap.parts import (
    LogPart,
    Parts,
    replay_parts,
)
from napas_gpt.gap.selection import Attribution, attribute, rejudge
from napas_gpt.gap.shrink import RUNAWAY_GROWTH, Shrink, shrink
from napas_gpt.gap.sim_model import StaticModel, build_sim_model, check_log
from napas_gpt.gap.terms import Candidate, OnAxes, acting_axes
from napas_gpt.progress import StageLog

__all__ = [
    "GapReport",
    "LogPart",
    "Parts",
    "diagnose",
    "localize_real",
    "replay_parts",
    "shrink",
]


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

    @property
    def shrink_text(self) -> str:
        """The shrink for a sentence: ``"32.3 %"``, or why it could not be computed (the
        sim with the fitted terms diverges: ``shrink_pct`` is NaN)."""
        if math.isfinite(self.shrink_pct):
            return f"{self.shrink_pct:.1f} %"
        reason = self.details.get("shrink", {}).get("not_computable") or "no re-simulation"
        return f"not computable ({reason})"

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


#: Why a named effect is taken off the axes where the re-simulated gap grows with it.
RUNAWAY_REASON = (
    f"re-simulated with it, the gap on these axes grows to more than {RUNAWAY_GROWTH:g} times "
    "the gap without it (a fit to the loop's own response, not a force); the attribution ran "
    "again without it there"
)


def _without(library: list[Candidate], removed: dict[str, list[str]]) -> list[Candidate]:
    """``library`` with each candidate of ``removed`` (name -> axis names) restricted to its
    other axes."""
    out: list[Candidate] = []
    for cand in library:
        axes = removed.get(cand.name)
        if not axes:
            out.append(cand)
            continue
        keep = [a for a in acting_axes(cand) if AXIS_NAMES[a] not in axes]
        if keep:
            out.append(OnAxes(cand, keep))
    return out


def _attribute_and_resimulate(
    library: list[Candidate], parts: Parts, model: Any, cfg: GapConfig, timing: dict[str, float]
) -> tuple[Attribution, Shrink]:
    """Attribution and re-simulation; while a named effect makes the re-simulated gap run
    away on some axes (:data:`~napas_gpt.gap.shrink.RUNAWAY_GROWTH`), the attribution runs
    again without it there, so the other terms are fitted without it too (a generic offset
    fitted beside a -90 % z gain error holds +82 N). Effects with which the loop diverges
    are taken off their axes (:func:`~napas_gpt.gap.selection.rejudge`). ``timing``
    gains the seconds of both, summed over the runs."""
    removed: dict[str, list[str]] = {}
    timing["attribution_s"] = timing["resimulation_s"] = 0.0
    while True:
        start = time.perf_counter()
        with single_threaded_blas():
            result = attribute(
                library, parts.train, parts.heldout, cfg.attribution, test=parts.test
            )
        middle = time.perf_counter()
        after = shrink(parts, result, model, cfg)
        timing["attribution_s"] += middle - start
        timing["resimulation_s"] += time.perf_counter() - middle
        if not after.runaway:
            break
        for name, axes in after.runaway.items():
            removed.setdefault(name, []).extend(axes)
        library = _without(library, after.runaway)
    after.detail["dropped_runaway"] = removed
    result = replace(
        result,
        steps=result.steps
        + [
            {"candidate": n, "stage": "re-simulation", "accepted": False, "axes": a}
            | {"reason": RUNAWAY_REASON}
            for n, a in removed.items()
        ],
    )
    result = rejudge(
        result,
        after.dropped,
        "the sim's closed loop diverges with it on these axes (fitted values that no "
        "stable machine has)",
        after.accepted,
    )
    return result, after


def diagnose(
    real_log: ClosedLoopLog,
    heldout_log: ClosedLoopLog | None = None,
    config: GapConfig | Mapping[str, Any] | DictConfig | None = None,
    *,
    static_model: StaticModel | None = None,
    candidates: list[Candidate] | None = None,
    progress: bool = False,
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
        progress: print a line to stderr as each stage starts and ends (a long log takes
            minutes: the time grows about linearly with its samples).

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
    stages = StageLog("diagnose", 5, enabled=progress)
    with stages.stage("replay", timing, "replay_s"):
        parts = replay_parts(real_log, heldout_log, model, cfg)
    with stages.stage("attribution and re-simulation"):
        result, after = _attribute_and_resimulate(library, parts, model, cfg, timing)
    with stages.stage("detection limits", timing, "detection_s"):
        limits = detection_limits(
            library,
            result.single_nonlinear,
            parts.test or parts.heldout,
            float(result.settings["z_critical"]),
        )
    with stages.stage("localization", timing, "localization_s"):
        loc, force_display_real, real_segments = localize_real(parts, result, cfg)
    with stages.stage("discrepancy model", timing, "discrepancy_s"):
        discrepancy_fits = discrepancy(parts, result, int(cfg.attribution.bootstrap.seed))
    timing["total_s"] = time.perf_counter() - t_start

    details = report_details(parts, result, model, after, cfg)
    add_uncertainty(details, result, after, discrepancy_fits, limits, library)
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
        arrays=report_arrays(parts, after, result.noise, force_display_real, real_segments),
    )
