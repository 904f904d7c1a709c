r"""Flights of the "real" twin, as a machine would record them: the twin of ``cfg.twin`` with
some of its loop effects switched on, flown in the closed loop.

* :func:`simulate_logs`: closed-loop logs of several trajectories, each with its own noise
  and air-mount realisation (the gap diagnosis's real and held-out logs);
* :func:`true_loop_forces`: what each enabled loop effect does along a reference (the
  ground truth a report compares a diagnosis with);
* :func:`fly_compensated`: the z error with no feedforward, the GP alone, the GP plus its
  exported compensation and the oracle, on shared noise (the closed loop of issue 12).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import REF_SIGNALS, CompensationSpec, reference_compensation
from napas_gpt.sim.compensation import oracle_compensation
from napas_gpt.sim.config import ControlConfig, SimConfig, TrajectoryConfig
from napas_gpt.sim.control import StageController
from napas_gpt.sim.experiment import (
    build_controller,
    build_trajectory,
    config_section,
    fly_trajectory,
    reduction_pct,
    sim_plant,
    z_error_metrics,
)
from napas_gpt.sim.feedforward import load_feedforward_predictor
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.reference import Reference
from napas_gpt.threads import torch_threads
from napas_gpt.twin.plant import build_twin

__all__ = ["COMPENSATED_VARIANTS", "fly_compensated", "simulate_logs", "true_loop_forces"]


def simulate_logs(
    cfg: Mapping[str, Any],
    trajectories: Mapping[str, TrajectoryConfig],
    predictor_path: str | Path | None,
    *,
    loop_effects: Sequence[str] = (),
    seed: int = 0,
) -> dict[str, ClosedLoopLog]:
    """Closed-loop logs of the twin on several trajectories, as a machine would record them.

    The "real" plant is ``cfg.twin`` with the loop effects named in ``loop_effects``
    (``twin.effects`` entries, e.g. ``eddy_damping``) switched on; the machine runs the
    rigid-body feedforward plus the exported predictor (None: rigid body only). Each
    trajectory gets its own noise and air-mount realisation (``seed`` + its index).

    Raises:
        NapasError: an unknown effect name, bad trajectory bounds, an unstable design.
    """
    controller, plant, sim_cfg = _real_plant(cfg, loop_effects, "simulate_logs")
    predictor = None if predictor_path is None else load_feedforward_predictor(predictor_path)
    logs: dict[str, ClosedLoopLog] = {}
    with torch_threads(sim_cfg.threads):
        for i, (name, traj_cfg) in enumerate(trajectories.items()):
            _, result = fly_trajectory(traj_cfg, controller, plant, sim_cfg, seed + i, predictor)
            meta = {"trajectory": asdict(traj_cfg), "variant": name}
            logs[name] = result.to_log(meta)
            logs[name].source = f"<twin log '{name}'>"
    return logs


def _real_plant(
    cfg: Mapping[str, Any], loop_effects: Sequence[str], where: str
) -> tuple[StageController, RigidBodyPlant, SimConfig]:
    """The controller, the "real" plant (``cfg.twin`` with ``loop_effects`` switched on)
    and the sim settings of ``cfg``."""
    if cfg is None or cfg.get("twin") is None:
        raise NapasError(f"{where}: the config has no 'twin' section")
    twin_cfg = OmegaConf.create(
        OmegaConf.to_container(cfg["twin"], resolve=True)
        if isinstance(cfg["twin"], DictConfig)
        else dict(cfg["twin"])
    )
    for name in loop_effects:
        if name not in twin_cfg.get("effects", {}):
            known = sorted(twin_cfg.get("effects", {}))
            raise NapasError(f"{where}: twin.effects has no '{name}'; known: {known}")
        twin_cfg.effects[name].enabled = True
    ctrl_cfg = config_section(cfg, "control", ControlConfig)
    sim_cfg = config_section(cfg, "sim", SimConfig)
    controller = build_controller(ctrl_cfg)
    return controller, sim_plant(build_twin(twin_cfg), sim_cfg), sim_cfg


def true_loop_forces(cfg: Mapping[str, Any], reference_signals: Any) -> dict[str, dict[str, Any]]:
    """What each enabled loop effect of the "real" twin ``cfg.twin`` does along a reference
    (T, 24): ``{effect: {"force_rms": {axis: rms [N, N m]}}}`` from the oracle's first-order
    model of it (:func:`~napas_gpt.sim.compensation.oracle_compensation`, ``F = -u``), or
    ``{"measurement_amplitude": m}`` for a sensor effect (no force). Ground truth, for
    reports that compare a diagnosis with the twin it ran on."""
    controller, plant, _ = _real_plant(cfg, (), "true_loop_forces")
    oracle = oracle_compensation(plant, controller.masses, reference_signals)
    out: dict[str, dict[str, Any]] = {}
    for effect in sorted({t.effect for t in oracle.terms}):
        only = CompensationSpec(
            [t for t in oracle.terms if t.effect == effect],
            oracle.ref_low,
            oracle.ref_high,
            np.full(6, 1e300),
        )
        u = reference_compensation(only, reference_signals)[0].numpy()
        rms = np.sqrt(np.mean(u**2, axis=0))
        out[effect] = {"force_rms": {a: float(r) for a, r in zip(AXIS_NAMES, rms) if r > 0}}
    for effect in plant.sensor_effects:
        if effect.enabled and effect.scale != 0.0:
            amplitude = float(effect.scale) * float(getattr(effect, "amplitude", math.nan))
            out[effect.name] = {"measurement_amplitude": amplitude}
            out[effect.name].update(_aliasing(effect, reference_signals, controller.fs))
    return out


def _aliasing(effect: Any, reference_signals: Any, fs: float) -> dict[str, float]:
    """For a sensor error periodic in a source axis' position (period ``lambda`` [m]): its
    frequency ``|v_src| / lambda`` [Hz] at the median moving speed, and the share of the
    moving samples where it is above the Nyquist frequency ``fs / 2`` (there the sampled
    error aliases to a wideband one). Empty for other sensor effects."""
    period, source = getattr(effect, "period", None), getattr(effect, "source_axis", None)
    if not period or source not in AXIS_NAMES:
        return {}
    speed = np.abs(np.asarray(reference_signals)[:, REF_SIGNALS.index(f"vel_{source}")])
    moving = speed[speed > 1e-9]
    if moving.size == 0:
        return {}
    frequency = moving / float(period)
    return {
        "error_frequency_hz": float(np.median(frequency)),
        "above_nyquist_share": float(np.mean(frequency > 0.5 * fs)),
        "nyquist_hz": 0.5 * fs,
    }


#: The runs of :func:`fly_compensated`, in batch order.
COMPENSATED_VARIANTS = ("none", "gp", "comp", "oracle")


def fly_compensated(
    cfg: Mapping[str, Any],
    trajectory: TrajectoryConfig,
    predictor_path: str | Path,
    compensated_path: str | Path,
    *,
    loop_effects: Sequence[str] = (),
    seed: int = 0,
    variants: Sequence[str] = COMPENSATED_VARIANTS,
) -> dict[str, Any]:
    """The z error with no feedforward, the GP alone, the GP plus its exported compensation
    (``compensated_path``: an artifact with a compensation function) and the oracle that
    knows every effect (the true static disturbance plus the compensation of the true loop
    effects, :func:`~napas_gpt.sim.compensation.oracle_compensation`), on the "real" twin
    (``cfg.twin`` with ``loop_effects`` on), shared noise.

    ``variants``: which of :data:`COMPENSATED_VARIANTS` to fly (the shared noise does not
    depend on the batch, so ``none`` and ``gp`` of an earlier run with the same seed need
    not be flown again). Returns ``l2_<v>``, ``linf_<v>``, ``l2cv_<v>`` (z) and
    ``l2_x_<v>``, ``l2_y_<v>`` [m] for each flown ``v``, and ``reduction_l2_<v>_pct`` [%]
    (z) against ``none`` when ``none`` is flown.
    """
    unknown = sorted(set(variants) - set(COMPENSATED_VARIANTS))
    if unknown or not variants:
        raise NapasError(
            f"fly_compensated: variants {list(variants)}; valid: {list(COMPENSATED_VARIANTS)}"
        )
    variants = [v for v in COMPENSATED_VARIANTS if v in variants]
    controller, plant, sim_cfg = _real_plant(cfg, loop_effects, "fly_compensated")
    traj = build_trajectory(trajectory, controller.fs)
    oracle = oracle_compensation(
        plant, controller.masses, Reference.from_trajectory(traj).signals()
    )
    gp = load_feedforward_predictor(predictor_path)
    comp = load_feedforward_predictor(compensated_path)
    feedforward = {"none": None, "gp": gp, "comp": comp, "oracle": "oracle"}
    compensation = {"none": None, "gp": None, "comp": "auto", "oracle": oracle}
    with torch_threads(sim_cfg.threads):
        result = simulate(
            traj,
            controller,
            plant,
            feedforward=[feedforward[v] for v in variants],
            compensation=[compensation[v] for v in variants],
            seed=seed,
            shared_noise=True,
            z_reference=trajectory.z_reference,
            options=sim_cfg.loop_options(),
        )
    out: dict[str, Any] = {"oracle_terms": [t.label() for t in oracle.terms]}
    for i, v in enumerate(variants):
        norms = z_error_metrics(result, i)
        for k in ("l2", "linf", "l2cv"):
            out[f"{k}_{v}"] = norms.get(k)
        for a, axis in ((0, "x"), (1, "y")):  # what an in-plane compensation acts on first
            err = result.error[i, :, a].detach().cpu().numpy()
            out[f"l2_{axis}_{v}"] = float(np.sqrt(np.mean(err**2)))
    if "none" in variants:
        for v in variants[1:]:
            out[f"reduction_l2_{v}_pct"] = reduction_pct(out["l2_none"], out[f"l2_{v}"])
    return out
