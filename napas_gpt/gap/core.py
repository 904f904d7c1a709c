r"""The diagnosis: where the sim-to-real gap lies, what causes it, how far it shrinks.

:func:`diagnose` runs, for a measured closed-loop log ("real") and optionally a second
log for validation ("held-out"; else the last ``split.heldout_fraction`` of the real log,
cut at a standstill):

1. *sim side*: replay each log's reference, feedforward and coil/metrology pose through
   the nominal model (:mod:`napas_gpt.gap.replay`: rigid body, controller, the learned
   static model as a plant term);
2. *gap*: real minus sim as a tracking error and as an equivalent force (``PS^-1``);
3. *where*: by axis, phase, band, space and regressor (:mod:`napas_gpt.gap.localize`);
4. *which*: fit every candidate (:mod:`napas_gpt.gap.candidates`) on the training data,
   rank them by the share of the *held-out* gap they explain, select several by greedy
   forward selection under a significance rule against a noise floor estimated from the
   data (:mod:`napas_gpt.gap.attribution`); the answer is an effect name, ``none`` or
   ``unexplained``;
5. *how far*: re-simulate the held-out log with the selected effects added and report the
   gap before and after, per axis, phase and band.

Nothing here reads the twin's ground truth in a log's meta or imports the twin: it runs on a user's
own logs.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from napas_gpt.data.log import AXES, ClosedLoopLog
from napas_gpt.errors import NapasError
from napas_gpt.gap.attribution import (
    Attribution,
    PartData,
    attribute,
    mask_segments,
    part_stats,
    segments_of,
)
from napas_gpt.gap.backends import replay_with, resolve_backend
from napas_gpt.gap.candidates import Candidate, build_candidates, signals_from_log
from napas_gpt.gap.localize import (
    PHASE_NAMES,
    by_band,
    by_phase,
    derive_phases,
    display_band,
    localization,
)
from napas_gpt.gap.replay import Gap, StaticModel, build_sim_model, check_log, compute_gap

__all__ = ["DEFAULTS", "GapReport", "diagnose", "merged_config"]

#: Library defaults (``conf/gap/default.yaml`` mirrors them; a test keeps both equal).
DEFAULTS: dict[str, Any] = {
    "sim": {
        "backend": "auto",
        "fs": 2000.0,
        "masses": None,
        "gravity": 9.81,
        "controller": {"bandwidth_hz": 9.5},
        "controller_mismatch": "error",
        "predictor": None,
        "pose_lowpass_hz": 10.0,
    },
    "split": {"mode": "blocks", "block_s": 0.5, "heldout_fraction": 0.4},
    "min_segment_s": 0.05,
    "attribution": {
        "noise": {
            "band_hz": [250.0, 0.45],
            "nperseg": 256,
            "residual_band_hz": [20.0, 0.45],
            "residual_nperseg": 1024,
            "weight_corner_hz": 50.0,
        },
        "significance": {
            "z_critical": 5.0,
            "min_step_fraction": 0.2,
            "min_explained": 0.5,
            "gap_excess_min": 0.05,
            "max_effects": 4,
        },
    },
    "localize": {
        "settling_time": 0.25,
        "display_lowpass_hz": 100.0,
        "bands": [0.0, 1.0, 5.0, 20.0, 100.0, "inf"],
        "space_bin": 0.002,
        "pitch_range": [0.015, 0.04],
    },
    "candidates": {
        "magnet_pitch_ripple": {"_target_": "napas_gpt.gap.candidates.MagnetPitchRipple"},
        "frame_coupling": {"_target_": "napas_gpt.gap.candidates.FrameCoupling"},
        "tilt_trend": {"_target_": "napas_gpt.gap.candidates.TiltTrend"},
        "eddy_damping": {"_target_": "napas_gpt.gap.candidates.EddyDamping"},
        "force_crosstalk": {"_target_": "napas_gpt.gap.candidates.ForceCrosstalk"},
        "actuator_delay": {"_target_": "napas_gpt.gap.candidates.ActuatorDelay"},
        "gain_error": {"_target_": "napas_gpt.gap.candidates.GainError"},
        "sensor_periodic_error": {"_target_": "napas_gpt.gap.candidates.SensorPeriodicError"},
    },
}


def merged_config(config: Mapping[str, Any] | DictConfig | None) -> dict[str, Any]:
    """:data:`DEFAULTS` overlaid with ``config`` (a ``gap`` mapping), as plain containers.

    ``candidates`` is replaced as a whole when given (so a config lists exactly the
    library it wants); every other section merges key by key.
    """
    base = OmegaConf.create(copy.deepcopy(DEFAULTS))
    if config is None:
        return OmegaConf.to_container(base, resolve=True)  # type: ignore[return-value]
    user = config if isinstance(config, DictConfig) else OmegaConf.create(dict(config))
    user_c = OmegaConf.to_container(user, resolve=True)
    assert isinstance(user_c, dict)
    unknown = sorted(set(user_c) - set(DEFAULTS))
    if unknown:
        raise NapasError(f"gap config: unknown key(s) {unknown}, expected {sorted(DEFAULTS)}")
    cands = user_c.pop("candidates", None)
    merged = OmegaConf.to_container(OmegaConf.merge(base, OmegaConf.create(user_c)), resolve=True)
    assert isinstance(merged, dict)
    if cands is not None:
        merged["candidates"] = cands
    return merged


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

    OpenBLAS threads cost more to wake than a (12000 x 16) product takes; on a loaded
    machine a threaded dot took 15 ms instead of 10 us. threadpoolctl is optional.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - optional
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _split_index(phase: np.ndarray, fraction: float) -> int:
    """Sample to cut a single log at: the standstill sample nearest the nominal split."""
    n = len(phase)
    nominal = int(round((1.0 - fraction) * n))
    still = np.nonzero(phase == 0)[0]
    if still.size == 0:
        return nominal
    i = int(still[np.argmin(np.abs(still - nominal))])
    # Keep both parts substantial: a standstill far from the nominal cut is not used.
    return i if abs(i - nominal) < 0.15 * n else nominal


def _split_mask(
    phase: np.ndarray, fs: float, cfg: Mapping[str, Any]
) -> tuple[np.ndarray, dict[str, Any]]:
    """Training-sample mask of a single log held out against itself (``split`` config).

    ``blocks`` (default): consecutive blocks of ``block_s`` seconds, two of every five
    held out (40 %), so both parts see every move and region of the path -- a static
    map fitted on one straight move cannot predict another one. ``tail``: the last
    ``heldout_fraction`` of the log, cut at a standstill (the strictest test, but the
    training part must then cover the held-out part's motions).
    """
    n = len(phase)
    mode = str(cfg.get("mode", "blocks"))
    mask = np.ones(n, dtype=bool)
    if mode == "tail":
        cut = _split_index(phase, float(cfg.get("heldout_fraction", 0.4)))
        mask[cut:] = False
        return mask, {"mode": "tail", "cut_sample": cut, "cut_time_s": cut / fs}
    if mode != "blocks":
        raise NapasError(f"gap.split.mode must be 'blocks' or 'tail', got {mode!r}")
    block = max(int(round(float(cfg.get("block_s", 0.5)) * fs)), 1)
    index = np.arange(n) // block
    mask = ~np.isin(index % 5, (1, 3))
    return mask, {"mode": "blocks", "block_s": block / fs, "heldout_blocks": "2 of every 5"}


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


def _rms_axes(x: np.ndarray, segments: list[tuple[int, int]]) -> dict[str, float]:
    mask = np.zeros(len(x), dtype=bool)
    for a, b in segments:
        mask[a:b] = True
    return {a: float(np.sqrt(np.nanmean(x[mask, i] ** 2))) for i, a in enumerate(AXES)}


def diagnose(
    real_log: ClosedLoopLog,
    heldout_log: ClosedLoopLog | None = None,
    config: Mapping[str, Any] | DictConfig | None = None,
    *,
    static_model: StaticModel | None = None,
    candidates: list[Candidate] | None = None,
) -> GapReport:
    """Diagnose the sim-to-real gap of ``real_log`` (module docstring).

    Args:
        real_log: the measured log the candidates are fitted on.
        heldout_log: a second log (another trajectory) to rank and validate on; None
            holds out the last part of ``real_log``.
        config: the ``gap`` config (:data:`DEFAULTS` for what it may contain).
        static_model: the learned static disturbance ``w (T x 8) -> F_z (T,)`` [N] as a
            plant term of the sim (overrides ``sim.predictor``).
        candidates: the candidate library (overrides ``config.candidates``).

    Raises:
        NapasError: bad logs (channels, lengths, NaN beyond 50 %, sample rate, controller),
            bad config.
    """
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    cfg = merged_config(config)
    sim_cfg = cfg["sim"]
    backend = resolve_backend(sim_cfg.get("backend", "auto"))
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
    library = candidates if candidates is not None else build_candidates(cfg["candidates"])
    model = build_sim_model(sim_cfg, real_log, static_model)
    if heldout_log is not None:
        # The held-out log must match the same sim (controller, rate): checked, not reused.
        build_sim_model(sim_cfg, heldout_log, model.static_model)
    fs = real_log.sample_rate
    min_seg = max(int(round(float(cfg["min_segment_s"]) * fs)), 64)
    loc_cfg = dict(cfg["localize"])
    loc_cfg["bands"] = [float(b) for b in loc_cfg["bands"]]

    # 1-2. Replays and gaps.
    t0 = time.perf_counter()
    pose_lp = sim_cfg.get("pose_lowpass_hz")
    sig_real = signals_from_log(real_log, model.masses, pose_lp)
    trace_real = replay_with(backend, real_log, model, (), sig_real)
    gap_real = compute_gap(real_log, trace_real, model.masses)
    phase_real = derive_phases(sig_real, float(loc_cfg["settling_time"]))
    if heldout_log is None:
        train_mask, split_info = _split_mask(phase_real, fs, cfg["split"])
        train = PartData(
            "train", sig_real, gap_real.force, mask_segments(gap_real.valid & train_mask, min_seg)
        )
        held = PartData(
            "heldout",
            sig_real,
            gap_real.force,
            mask_segments(gap_real.valid & ~train_mask, min_seg),
        )
        held_log, sig_held, gap_held, phase_held = real_log, sig_real, gap_real, phase_real
    else:
        sig_held = signals_from_log(heldout_log, model.masses, pose_lp)
        trace_held = replay_with(backend, heldout_log, model, (), sig_held)
        gap_held = compute_gap(heldout_log, trace_held, model.masses)
        phase_held = derive_phases(sig_held, float(loc_cfg["settling_time"]))
        train = PartData(
            "train",
            sig_real,
            gap_real.force,
            segments_of(gap_real.valid, 0, len(real_log), min_seg),
        )
        held = PartData(
            "heldout",
            sig_held,
            gap_held.force,
            segments_of(gap_held.valid, 0, len(heldout_log), min_seg),
        )
        held_log = heldout_log
        split_info = {"mode": "second log", "heldout_source": heldout_log.source}
    for part in (train, held):
        if part.n < 4 * min_seg:
            raise NapasError(
                f"diagnose: the {part.name} part has only {part.n} valid samples "
                f"(need >= {4 * min_seg}); give a longer log or a held-out log"
            )
    timing["replay_s"] = time.perf_counter() - t0

    # 4. Attribution.
    t0 = time.perf_counter()
    with _single_threaded_blas():
        result: Attribution = attribute(library, train, held, cfg["attribution"])
    noise = result.noise
    timing["attribution_s"] = time.perf_counter() - t0

    # 3. Localization on the real log (where the gap lies), with the data's noise floor.
    t0 = time.perf_counter()
    real_segments = segments_of(gap_real.valid, 0, len(real_log), min_seg)
    whole = PartData("real", sig_real, gap_real.force, real_segments)
    whole.prepare(noise)
    stats_real = part_stats(whole.y, whole)  # type: ignore[arg-type]
    excess_ratio = stats_real.excess() / np.maximum(stats_real.noise, 1e-300)
    present_real = [
        a
        for a, p in zip(
            AXES,
            stats_real.present(
                float(result.settings["z_critical"]), float(result.settings["gap_excess_min"])
            ),
        )
        if p
    ]
    loc, force_display_real = localization(
        sig_real,
        phase_real,
        gap_real.error,
        gap_real.force,
        real_segments,
        noise,
        excess_ratio,
        present_real,
        loc_cfg,
    )
    timing["localization_s"] = time.perf_counter() - t0

    # 5. Shrink: re-simulate the held-out log with the selected effects.
    t0 = time.perf_counter()
    terms = [f.loop_term(sig_held) for f in result.selected]
    if terms:
        trace_after = replay_with(backend, held_log, model, terms, sig_held)
        gap_after = compute_gap(held_log, trace_after, model.masses)
    else:
        gap_after = gap_held
    held_after = PartData("heldout_after", sig_held, gap_after.force, held.segments)
    held_after.prepare(noise)
    held_after.floor = result.heldout_noise
    stats_after = part_stats(held_after.y, held_after)  # type: ignore[arg-type]
    stats_before = result.heldout_stats
    excess_after = float(max(stats_after.excess().sum(), 0.0))
    # What "100 %" can mean: a remaining gap of 2 sigma of the noise energy is not
    # measurable, so shrinks above this cannot be told apart.
    noise_sd = float(np.sqrt(np.sum(stats_after.noise_std**2)))
    resolution = 100.0 * (1.0 - math.sqrt(min(2.0 * noise_sd / result.heldout_gap_energy, 1.0)))
    shrink = (
        100.0 * (1.0 - math.sqrt(min(excess_after / result.heldout_gap_energy, 1e6)))
        if terms
        else 0.0
    )
    cutoff = float(loc_cfg["display_lowpass_hz"])
    fd_before = display_band(np.nan_to_num(gap_held.force), held.segments, fs, cutoff)
    fd_after = display_band(np.nan_to_num(gap_after.force), held.segments, fs, cutoff)
    rms_before = _rms_axes(gap_held.error, held.segments)
    rms_after = _rms_axes(gap_after.error, held.segments)
    per_axis = {}
    for i, a in enumerate(AXES):
        eb, ea = float(stats_before.excess()[i]), float(max(stats_after.excess()[i], 0.0))
        fb = float(np.sqrt(np.nanmean(fd_before[np.isfinite(fd_before[:, i]), i] ** 2)))
        fa = float(np.sqrt(np.nanmean(fd_after[np.isfinite(fd_after[:, i]), i] ** 2)))
        per_axis[a] = {
            "error_rms_before": rms_before[a],
            "error_rms_after": rms_after[a],
            "error_shrink_pct": 100.0 * (1.0 - rms_after[a] / rms_before[a])
            if rms_before[a] > 0
            else 0.0,
            "force_rms_before": fb,
            "force_rms_after": fa,
            "excess_shrink_pct": 100.0 * (1.0 - math.sqrt(ea / eb)) if eb > 0 and terms else 0.0,
        }
    shrink_detail = {
        "on": held_log.source + (" (held-out part)" if heldout_log is None else ""),
        "definition": "100 (1 - sqrt(E_after / E_before)), E = held-out whitened gap energy "
        "above the noise floor (the gap itself, not the sensor noise); E_before is at least "
        "what the selected effects remove in the fit (a gap near the detection limit)",
        "heldout_gap_energy": result.heldout_gap_energy,
        "resolution_pct": resolution if terms else 0.0,
        "heldout_gap_energy_after": excess_after,
        "per_axis": per_axis,
        "by_phase": {
            "before": by_phase(phase_held, gap_held.error, fd_before, held.segments),
            "after": by_phase(phase_held, gap_after.error, fd_after, held.segments),
        },
        "by_band": {
            "before": by_band(
                np.nan_to_num(gap_held.force),
                np.nan_to_num(gap_held.error),
                held.segments,
                fs,
                noise,
                loc_cfg["bands"],
            ),
            "after": by_band(
                np.nan_to_num(gap_after.force),
                np.nan_to_num(gap_after.error),
                held.segments,
                fs,
                noise,
                loc_cfg["bands"],
            ),
        },
    }
    timing["resimulation_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start

    # Candidates nearly as good as the first selected one, alone: the data do not tell
    # them apart well (e.g. a gain error and a frame coupling with a constant pose, both a
    # constant z force). Reported, not asserted.
    alternatives = []
    if result.selected:
        first = next(r for r in result.ranking if r.effect == result.selected[0].name)
        chosen = {f.name for f in result.selected}
        alternatives = [
            {"effect": r.effect, "explained_heldout_pct": r.explained_heldout_pct}
            for r in result.ranking
            if r.effect not in chosen
            and r.significant
            and r.explained_heldout_pct >= 0.75 * first.explained_heldout_pct
        ]
    details = {
        "decision": result.decision,
        "alternatives": alternatives,
        "display_lowpass_hz": cutoff,
        "explained_heldout_pct": result.explained_pct,
        "partial": [{"effect": f.name, "params": f.parameters()} for f in result.partial],
        "selected_params": {f.name: f.parameters() for f in result.selected},
        # Standard errors of the linear parameters (training fit; the larger of the
        # classical and a 0.5 s block-robust estimate); a value within ~2 of them is not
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
        "noise_floor": noise.to_dict(),
        "noise_floor_heldout": result.heldout_noise.to_dict(),
        "gap_force_rms_before": {a: per_axis[a]["force_rms_before"] for a in AXES},
        "gap_force_rms_after": {a: per_axis[a]["force_rms_after"] for a in AXES},
        "shrink": shrink_detail,
        "data": {
            "real": _nan_report(real_log, gap_real),
            "heldout": _nan_report(held_log, gap_held) if heldout_log is not None else None,
            "split": split_info,
            "train_samples": train.n,
            "heldout_samples": held.n,
        },
        "sim": {
            "backend": backend,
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
        "timing_s": timing,
    }
    arrays = {
        "t_real": real_log.t,
        "phase_real": phase_real,
        "error_real": gap_real.error,
        "force_display_real": force_display_real,
        "force_real": gap_real.force,
        "segments_real": real_segments,
        "t_held": held_log.t,
        "phase_held": phase_held,
        "held_segments": held.segments,
        "error_held_before": gap_held.error,
        "error_held_after": gap_after.error,
        "force_held_before": fd_before,
        "force_held_after": fd_after,
        "noise": noise,
        "fs": fs,
        "phase_names": PHASE_NAMES,
        "has_after": bool(terms),
    }
    return GapReport(
        top_effect=result.top_effect,
        selected=[f.name for f in result.selected],
        ranking=[r.to_dict() for r in result.ranking],
        gap_rms_before=rms_before,
        gap_rms_after=rms_after,
        shrink_pct=float(shrink),
        localization=loc,
        details=details,
        arrays=arrays,
    )
