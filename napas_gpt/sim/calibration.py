r"""Calibration of the machine preset (``twin=napas_machine``) to the paper's Tables 2-3.

The preset is the twin of ``conf/twin/napas.yaml`` (same static effects: the grid, the GP
and its export do not change) with the loop effects of :data:`MACHINE_EFFECTS` switched
on. Each effect has a one-line justification and a physically plausible range; the few
*searched* magnitudes are fitted so that the closed-loop validation
(:func:`~napas_gpt.sim.experiment.run_validation`), flown with an exported GP predictor,
reproduces the paper's six numbers (:data:`~napas_gpt.constants.PAPER_VALIDATION`).

Method (one closed-loop run per searched effect, then a search on arrays):

1. ``e_0``: the z error of the feedforwards ``none`` and ``gp`` with the fixed effects on
   and the searched ones off; ``d_i = e_i - e_0`` with effect ``i`` alone added at its
   base magnitude (scale 1). Every searched effect is linear in the parameters its scale
   multiplies, and the loop is linear in the forces, so
   ``e(s) = e_0 + sum_i s_i d_i`` up to the small change of the static disturbance with
   the effect's own position change.
2. The loss of the six metrics of ``e(s)`` against the paper, in units of the bands
   (+-30 % on a log scale for the errors, +-10 points for the reductions), summed in
   squares, is minimised over the scale box: a coarse grid, then L-BFGS-B from its best.
3. The fitted preset is flown once through ``run_validation`` (no superposition): those
   are the numbers written into the preset and reported.

The split between effects is an assumption about a machine we do not have: the paper
reports the total error only. Which effects exist on the machine, and how large, is what
the gap diagnosis of the validation logs is for.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize
import yaml
from omegaconf import DictConfig, OmegaConf

from napas_gpt.constants import PAPER_VALIDATION
from napas_gpt.errors import NapasError
from napas_gpt.io import atomic_write_text
from napas_gpt.sim.config import ControlConfig, SimConfig, TrajectoryConfig
from napas_gpt.sim.experiment import (
    build_controller,
    build_trajectory,
    config_section,
    error_norms,
    reduction_pct,
    run_validation,
)
from napas_gpt.sim.feedforward import load_feedforward_predictor
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin.plant import build_twin

__all__ = [
    "BANDS",
    "MACHINE_EFFECTS",
    "Basis",
    "CalibrationResult",
    "MachineEffect",
    "basis_errors",
    "calibrate",
    "calibration_loss",
    "calibration_table",
    "paper_comparison_table",
    "within_band",
    "fit_scales",
    "load_preset",
    "machine_twin_config",
    "preset_yaml",
    "superposed_metrics",
]


@dataclass(frozen=True)
class MachineEffect:
    """One loop effect of the machine preset.

    ``params``: the effect's parameters at scale 1 (the rest keep their class defaults);
    ``linear``: those the calibrated scale multiplies (the effect is linear in them);
    ``bounds``: the scale range searched, or None (fixed at 1); ``why``: one-line
    justification; ``plausible``: the physically plausible range, in physical units.
    """

    name: str
    params: Mapping[str, Any]
    linear: tuple[str, ...]
    bounds: tuple[float, float] | None
    why: str
    plausible: str


#: The preset's loop effects. Searched: the ones the gap diagnosis can name and a
#: feedforward can compensate (crosstalk, eddy currents), and one small sensor effect that
#: no feedforward can; fixed: the computation delay, a property of the 2 kHz controller.
MACHINE_EFFECTS: tuple[MachineEffect, ...] = (
    MachineEffect(
        "force_crosstalk",
        {"x_to_z": 0.02, "y_to_z": -0.015},
        ("x_to_z", "y_to_z"),
        (0.25, 2.5),
        "commutation for a magnet array located ~0.1 mm off: the force direction errs by "
        "2 pi d / p ~ 2 % on the 27 mm pitch, so ~2 % of F_x,y,cmd lands on z",
        "|k| 0.5-5 % (commutation position error 0.02-0.2 mm)",
    ),
    MachineEffect(
        "eddy_damping",
        {"damping": 40.0, "drag": 20.0, "characteristic_speed": 2.0},
        ("damping", "drag"),
        (0.1, 2.5),
        "eddy currents in the coil array's conductive parts under the moving magnets: drag "
        "c_d v, lift c_d v^2 / w, z damping c_z v_z",
        "c_d 2-50 N s/m, c_z 4-100 N s/m, w 2-45 m/s (thin-sheet formula, 1 mm aluminium: 45)",
    ),
    MachineEffect(
        "sensor_periodic_error",
        {"amplitude": 5e-9},
        ("amplitude",),
        (0.2, 2.0),
        "interferometer periodic nonlinearity on z (polarisation mixing), the effect no "
        "feedforward can remove",
        "1-10 nm at the 316.4 nm He-Ne half wavelength",
    ),
    MachineEffect(
        "actuator_delay",
        {"delay": 1e-3},
        (),
        None,
        "one sample of computation plus amplifier and ZOH latency at 2 kHz",
        "0.5-2 ms",
    ),
)

#: Loop effects the preset leaves off, and why.
MACHINE_OFF: dict[str, str] = {
    "gain_error": "a z gain error scales the held m g: a constant the integrator absorbs, "
    "and on z it is confused with a payload (mass) error by the diagnosis",
}

#: Half-widths of the paper bands: relative for the errors [-], points for reductions [%].
BANDS: dict[str, float] = {
    "l2_none": 0.30,
    "linf_none": 0.30,
    "l2cv_none": 0.30,
    "reduction_l2_pct": 10.0,
    "reduction_linf_pct": 10.0,
    "reduction_l2cv_pct": 10.0,
}


def _searched(effects: Sequence[MachineEffect]) -> list[MachineEffect]:
    return [e for e in effects if e.bounds is not None]


def machine_twin_config(
    twin: Mapping[str, Any],
    scales: Mapping[str, float],
    effects: Sequence[MachineEffect] = MACHINE_EFFECTS,
) -> DictConfig:
    """``twin`` with the machine's loop effects on: ``params`` with the ``linear`` ones
    times ``scales[name]`` (missing: 1; 0 switches the effect off)."""
    raw = OmegaConf.to_container(twin, resolve=True) if OmegaConf.is_config(twin) else twin
    cfg = OmegaConf.create(dict(raw))
    known = set(cfg.get("effects", {}))
    for effect in effects:
        if effect.name not in known:
            raise NapasError(f"machine preset: twin.effects has no '{effect.name}'")
        scale = float(scales.get(effect.name, 1.0))
        node = cfg.effects[effect.name]
        for key, value in effect.params.items():
            node[key] = value * scale if key in effect.linear else value
        node.enabled = scale != 0.0
    for name in MACHINE_OFF:
        if name in known:
            cfg.effects[name].enabled = False
    return cfg


@dataclass
class Basis:
    """The z errors of the superposition (module docstring): ``e0`` (2 x T, feedforward
    none and gp), ``delta`` (K x 2 x T, one per searched effect in ``names``) [m] and the
    (T,) constant-velocity mask."""

    names: list[str]
    e0: np.ndarray
    delta: np.ndarray
    constant_velocity: np.ndarray
    seconds: float = 0.0


def basis_errors(
    cfg: Mapping[str, Any],
    predictor_path: str | Path,
    effects: Sequence[MachineEffect] = MACHINE_EFFECTS,
) -> Basis:
    """One closed-loop run for the fixed effects, one per searched effect (none and gp
    in one batch, shared noise, ``cfg.seed``) on ``cfg.trajectory``."""
    t0 = time.perf_counter()
    traj_cfg = config_section(cfg, "trajectory", TrajectoryConfig)
    sim_cfg = config_section(cfg, "sim", SimConfig)
    controller = build_controller(config_section(cfg, "control", ControlConfig))
    trajectory = build_trajectory(traj_cfg, controller.fs)
    predictor = load_feedforward_predictor(predictor_path)
    seed = int(cfg.get("seed", 0) or 0)
    searched = _searched(effects)

    def z_error(scales: Mapping[str, float]) -> np.ndarray:
        twin = build_twin(machine_twin_config(cfg["twin"], scales, effects))
        plant = plant_from_twin(twin, noise=sim_cfg.noise, rotation_noise=sim_cfg.rotation_noise)
        result = simulate(
            trajectory,
            controller,
            plant,
            feedforward=[None, predictor],
            seed=seed,
            shared_noise=True,
            z_reference=traj_cfg.z_reference,
            options=sim_cfg.loop_options(),
        )
        return result.error[:, :, 2].detach().cpu().numpy()

    off = {e.name: 0.0 for e in searched}
    e0 = z_error(off)
    delta = np.stack([z_error({**off, e.name: 1.0}) - e0 for e in searched])
    return Basis(
        [e.name for e in searched],
        e0,
        delta,
        np.asarray(trajectory.constant_velocity, dtype=bool),
        time.perf_counter() - t0,
    )


def superposed_metrics(basis: Basis, scales: Sequence[float]) -> dict[str, float]:
    """The six paper metrics of ``e_0 + sum_i s_i d_i`` (errors [m], reductions [%])."""
    error = basis.e0 + np.tensordot(np.asarray(scales, dtype=np.float64), basis.delta, axes=1)
    none = error_norms(error[0], basis.constant_velocity)
    gp = error_norms(error[1], basis.constant_velocity)
    out = {f"{k}_none": none[k] for k in ("l2", "linf", "l2cv")}
    for k in ("l2", "linf", "l2cv"):
        out[f"reduction_{k}_pct"] = reduction_pct(none[k], gp[k])
    return out


def calibration_loss(metrics: Mapping[str, Any]) -> float:
    """Sum of squared distances to :data:`PAPER_VALIDATION` in band units (log ratio over
    ``log(1 + band)`` for the errors, difference over the band for the reductions)."""
    loss = 0.0
    for key, target in PAPER_VALIDATION.items():
        value = metrics.get(key)
        if value is None:
            return math.inf
        if key.startswith("reduction"):
            loss += ((value - target) / BANDS[key]) ** 2
        else:
            loss += (math.log(value / target) / math.log(1.0 + BANDS[key])) ** 2
    return loss


def fit_scales(
    basis: Basis, effects: Sequence[MachineEffect] = MACHINE_EFFECTS, *, grid_points: int = 7
) -> dict[str, float]:
    """Scales in the box of the searched effects minimising :func:`calibration_loss` of the
    superposed metrics: the best of a ``grid_points``-per-axis log grid, then L-BFGS-B."""
    bounds = [e.bounds for e in _searched(effects)]
    if [e.name for e in _searched(effects)] != basis.names:
        raise NapasError("fit_scales: the basis was computed for other effects")
    if grid_points < 2:
        raise NapasError(f"fit_scales: grid_points must be >= 2, got {grid_points}")
    axes = [np.geomspace(lo, hi, grid_points) for lo, hi in bounds]

    def loss(scales: Sequence[float]) -> float:
        return calibration_loss(superposed_metrics(basis, scales))

    best = min(itertools.product(*axes), key=loss)
    fitted = scipy.optimize.minimize(loss, np.asarray(best), method="L-BFGS-B", bounds=bounds)
    x = fitted.x if fitted.fun <= loss(best) else np.asarray(best)
    return {name: float(v) for name, v in zip(basis.names, x)}


def within_band(key: str, value: float | None) -> bool:
    """Whether ``value`` of the metric ``key`` lies in its paper band (:data:`BANDS`)."""
    if value is None:
        return False
    target, band = PAPER_VALIDATION[key], BANDS[key]
    if key.startswith("reduction"):
        return abs(value - target) <= band + 1e-9
    return abs(value / target - 1.0) <= band + 1e-9


def _shown(key: str, value: float | None, digits: int = 2) -> str:
    if value is None:
        return "-"
    return f"{value:.1f} %" if key.startswith("reduction") else f"{1e6 * value:.{digits}f} um"


def _band_text(key: str) -> str:
    band = BANDS[key]
    return f"+-{band:.0f} points" if key.startswith("reduction") else f"+-{100 * band:.0f} %"


def calibration_table(achieved: Mapping[str, Any]) -> str:
    """Markdown: paper | twin | band | within it, for the six metrics."""
    rows = ["| metric | paper | twin | band | within |", "|---|---:|---:|---|:-:|"]
    for key, target in PAPER_VALIDATION.items():
        value = achieved.get(key)
        ok = "yes" if within_band(key, value) else "no"
        rows.append(
            f"| {key} | {_shown(key, target, 1)} | {_shown(key, value)} | {_band_text(key)} | {ok} |"
        )
    return "\n".join(rows)


def paper_comparison_table(runs: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown: metric | paper | one column per run (its value, "in" or "out" of the band)
    | band, for the six metrics; ``runs`` maps a column label to metrics under the
    :data:`PAPER_VALIDATION` keys."""
    head = "| metric | paper | " + " | ".join(runs) + " | band |"
    rows = [head, "|---|---:|" + "---:|" * len(runs) + "---|"]
    for key, target in PAPER_VALIDATION.items():
        cells = [
            f"{_shown(key, m.get(key))} ({'in' if within_band(key, m.get(key)) else 'out'})"
            for m in runs.values()
        ]
        rows.append(
            f"| {key} | {_shown(key, target, 1)} | " + " | ".join(cells) + f" | {_band_text(key)} |"
        )
    return "\n".join(rows)


def preset_yaml(
    scales: Mapping[str, float],
    achieved: Mapping[str, Any],
    effects: Sequence[MachineEffect] = MACHINE_EFFECTS,
    *,
    command: str = "python scripts/calibrate_twin.py predictor=<predictor.pt>",
) -> str:
    """The text of ``conf/twin/napas_machine.yaml``: ``base_napas`` plus the loop effects
    at their calibrated magnitudes, each with its justification and plausible range."""
    lines = [
        "# The paper's machine: the twin of napas.yaml (same static effects, so the same grid",
        "# and GP) with loop effects on at plausible magnitudes for a ~10 kg planar motor,",
        "# calibrated so that the closed-loop validation (trajectory=paper_machine) flown with",
        "# the exported GP reproduces the paper's Tables 2-3 (napas_gpt.sim.calibration).",
        "# ASSUMPTION: the split between the effects is an assumption about a machine we do not have;",
        "# the paper reports only the total z error, and the effects are not measured.",
        f"# Written by: {command} (do not edit by hand; re-run it).",
        "# Achieved at calibration (paper | twin | band | within):",
    ]
    rows = calibration_table(achieved).splitlines()[2:]
    lines += [f"#   {row}" for row in rows]
    missed = [row.split("|")[1].strip() for row in rows if row.endswith("| no |")]
    if missed and achieved:
        edge = [
            e.name
            for e in effects
            if e.bounds is not None and float(scales.get(e.name, 1.0)) in e.bounds
        ]
        lines.append(
            f"# MISSED: {', '.join(missed)}; at the edge of the plausible range: "
            f"{', '.join(edge) or 'none'} (the bands are out of reach of these effects)"
        )
    lines += [
        "# Use: python scripts/simulate.py twin=napas_machine trajectory=paper_machine predictor=...",
        "defaults:",
        "  - base_napas",
        "  - _self_",
        "",
        "effects:",
    ]
    for effect in effects:
        scale = float(scales.get(effect.name, 1.0))
        searched = "calibrated" if effect.bounds is not None else "fixed"
        lines += [
            f"  {effect.name}:",
            f"    # {effect.why}",
            f"    # plausible: {effect.plausible}; {searched}, scale {scale:.3g} of the base",
            "    enabled: true",
        ]
        for key, value in effect.params.items():
            value = value * scale if key in effect.linear else value
            lines.append(f"    {key}: {yaml.safe_dump(float(value)).splitlines()[0]}")
    for name, why in MACHINE_OFF.items():
        lines += [f"  {name}:", f"    # off: {why}", "    enabled: false"]
    return "\n".join(lines) + "\n"


def load_preset(path: str | Path, base: Mapping[str, Any]) -> DictConfig:
    """A preset file over the twin config ``base`` (what Hydra composes for it)."""
    try:
        raw = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise NapasError(f"machine preset {path}: cannot read it ({err})") from None
    if not isinstance(raw, dict):
        raise NapasError(f"machine preset {path}: not a mapping")
    raw.pop("defaults", None)
    return OmegaConf.merge(OmegaConf.create(dict(base)), raw)


@dataclass
class CalibrationResult:
    """What :func:`calibrate` found: the scales, the superposed and the flown metrics,
    the markdown table, the preset path and the seconds per stage."""

    scales: dict[str, float]
    superposed: dict[str, float]
    achieved: dict[str, Any]
    table: str
    preset: Path
    seconds: dict[str, float] = field(default_factory=dict)


def calibrate(
    cfg: Mapping[str, Any],
    predictor_path: str | Path,
    out_dir: str | Path,
    preset_path: str | Path,
    *,
    grid_points: int = 7,
    command: str | None = None,
) -> CalibrationResult:
    """Fit the searched magnitudes (module docstring), fly the fitted preset through
    :func:`run_validation` into ``out_dir`` and write the preset to ``preset_path``
    atomically. ``cfg`` is composed like ``conf/simulate.yaml`` (``twin`` the base twin)."""
    if cfg is None or cfg.get("twin") is None:
        raise NapasError("calibrate: the config has no 'twin' section")
    if predictor_path is None or not Path(str(predictor_path)).is_file():
        raise NapasError(f"calibrate: predictor={predictor_path} is not a file (an exported .pt)")
    basis = basis_errors(cfg, predictor_path)
    t0 = time.perf_counter()
    scales = fit_scales(basis, grid_points=grid_points)
    superposed = superposed_metrics(basis, [scales[n] for n in basis.names])
    t_fit = time.perf_counter() - t0
    flown = OmegaConf.create(
        OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    )
    flown.twin = machine_twin_config(cfg["twin"], scales)
    t0 = time.perf_counter()
    achieved = run_validation(flown, out_dir, predictor_path, verbose=False)
    t_fly = time.perf_counter() - t0
    text = preset_yaml(scales, achieved, **({"command": command} if command else {}))
    preset = atomic_write_text(preset_path, text)
    return CalibrationResult(
        scales,
        superposed,
        achieved,
        calibration_table(achieved),
        preset,
        {"basis": basis.seconds, "fit": t_fit, "validation": t_fly},
    )
