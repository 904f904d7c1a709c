r"""The closed-loop validation of the GP feedforward (paper Section 4, Tables 2-3, Fig. 5).

Three runs of the same experiment on the twin (same noise and air-mount motion, so the
differences are the feedforward's alone): feedforward ``none`` (rigid body only), ``gp``
(rigid body + ``-F_dist_hat`` from an exported predictor file) and ``oracle`` (rigid body
+ the twin's true ``-F_dist`` at the reference and true pose: the upper bound of any static
feedforward). Metrics as in the paper: ``l2/sqrt(N)`` and ``l_inf`` of the z error over
the whole trajectory and over the constant-velocity intervals.

Trajectory bounds (``conf/trajectory/paper.yaml``)
--------------------------------------------------
The paper gives the path (``paper_validation_waypoints``: +y, diagonal +x/-y, +y, back to
the start in x, y in [0.015, 0.055] m) but no bounds. The scan speed is set by the paper's
uncompensated error, 6.4 um l2/sqrt(N) (Table 3): the temporal frequency of the ripple
``v / pitch`` lies below the integrator corner of the 9.5 Hz loop, where
``|PS| ~ omega / k_i``, so the error grows roughly linearly with the speed, and the
default 2 mm/s meets the paper's three uncompensated numbers within 25 %
(:func:`speed_sweep` recomputes the error against the speed; ``sim.speed_sweep=[...]`` in
the config; measured table in ``docs/benchmarks.md``). Gentle acceleration bounds keep the
in-plane forces (``m a`` < 0.2 N) small, as in a scanning test.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from napas_gpt.data.log import save_log
from napas_gpt.errors import NapasError, positive_number, whole_number
from napas_gpt.io import atomic_write_json

# pyplot through the figures module, which selects the file-only Agg backend first.
from napas_gpt.report.figures import plt, save_figure
from napas_gpt.sim.config import ControlConfig, SimConfig, TrajectoryConfig
from napas_gpt.sim.control import StageController, design_controller
from napas_gpt.sim.feedforward import load_feedforward_predictor
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.result import SimResult
from napas_gpt.sim.trajectory import Trajectory, paper_validation_waypoints, xy_path
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.threads import torch_threads
from napas_gpt.twin.plant import Twin, build_twin

__all__ = [
    "build_controller",
    "build_trajectory",
    "config_section",
    "effect_z_error_change",
    "error_norms",
    "fly_trajectory",
    "plot_validation",
    "reduction_pct",
    "run_validation",
    "sim_plant",
    "speed_sweep",
    "validation_table",
    "z_error_metrics",
]

VARIANTS = ("none", "gp", "oracle")


def config_section(
    cfg: Mapping[str, Any] | None, key: str, kind: type, where: str | None = None
) -> Any:
    """Dataclass ``kind`` from ``cfg[key]`` (missing keys: defaults; unknown: NapasError).

    ``where`` names the section in errors (default ``key``).
    """
    where = key if where is None else where
    raw = cfg.get(key) if cfg is not None else None
    if raw is None:
        return kind()
    data = OmegaConf.to_container(raw, resolve=True) if isinstance(raw, DictConfig) else dict(raw)
    known = set(kind.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    if unknown:
        raise NapasError(f"{where}: unknown key(s) {unknown}; valid: {sorted(known)}")
    return kind(**data)


def build_trajectory(config: TrajectoryConfig, fs: float) -> Trajectory:
    """The x-y reference of ``config`` sampled at ``fs`` (bounds checked by ``xy_path``)."""
    waypoints = paper_validation_waypoints() if config.waypoints is None else config.waypoints
    for name in ("vmax", "amax", "jmax", "dmax"):
        value = getattr(config, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise NapasError(f"trajectory.{name} must be a positive number, got {value!r}")
    return xy_path(
        waypoints,
        config.vmax,
        config.amax,
        config.jmax,
        config.dmax,
        1.0 / float(fs),
        config.dwell,
        lead_in=config.lead_in,
        lead_out=config.lead_out,
    )


def fly_trajectory(
    config: TrajectoryConfig,
    controller: StageController,
    plant: RigidBodyPlant,
    sim: SimConfig,
    seed: int,
    feedforward: Any = None,
) -> tuple[Trajectory, SimResult]:
    """One closed-loop run of the trajectory ``config`` describes (its own z level)."""
    trajectory = build_trajectory(config, controller.fs)
    result = simulate(
        trajectory,
        controller,
        plant,
        feedforward=feedforward,
        seed=seed,
        z_reference=config.z_reference,
        options=sim.loop_options(),
    )
    return trajectory, result


def build_controller(config: ControlConfig) -> StageController:
    """:func:`design_controller` of ``config``; an unstable design raises (margins shown)."""
    return design_controller(**asdict(config))


def z_error_metrics(result: SimResult, index: int = 0) -> dict[str, float]:
    r"""Paper Tables 2-3 for one run: ``l2/sqrt(N)`` and ``l_inf`` of the measured z error.

    ``l2 = sqrt(sum e_k^2 / N)``, ``linf = max |e_k|`` over the whole trajectory, and the
    same over the constant-velocity samples (``l2cv``, ``linfcv``; None without any) [m].
    """
    return error_norms(result.error[index, :, 2].detach().cpu().numpy(), result.constant_velocity)


def error_norms(error: np.ndarray, constant_velocity: np.ndarray) -> dict[str, float]:
    """:func:`z_error_metrics` of a plain error signal ``error`` (T,) [m] and the (T,) bool
    constant-velocity mask."""
    error = np.asarray(error, dtype=np.float64)
    cv = np.asarray(constant_velocity, dtype=bool)
    out = {"l2": float(np.sqrt(np.mean(error**2))), "linf": float(np.max(np.abs(error)))}
    if cv.any():
        out["l2cv"] = float(np.sqrt(np.mean(error[cv] ** 2)))
        out["linfcv"] = float(np.max(np.abs(error[cv])))
    else:
        out["l2cv"] = out["linfcv"] = None  # type: ignore[assignment]
    return out


def reduction_pct(before: float | None, after: float | None) -> float | None:
    """``100 (1 - after / before)`` [%]; None if either is missing or ``before`` <= 0."""
    if after is None or before is None or not before > 0:
        return None
    return 100.0 * (1.0 - after / before)


def sim_plant(twin: Twin, sim: SimConfig) -> RigidBodyPlant:
    """The twin as the loop simulates it, with the sensor noise of ``sim``."""
    return plant_from_twin(twin, noise=sim.noise, rotation_noise=sim.rotation_noise)


def _error_metrics(per_run: Mapping[str, dict[str, float]], extra: list[str]) -> dict[str, Any]:
    """The z-error figures of each variant [m] and their reductions against ``none`` [%]
    (:func:`run_validation`'s keys; the gp ones None where gp did not run)."""
    metrics: dict[str, Any] = {}
    for name in ("l2", "linf", "l2cv", "linfcv"):
        for v in VARIANTS:
            metrics[f"{name}_{v}"] = per_run[v][name] if v in per_run else None
    for name in ("l2", "linf", "l2cv", "linfcv"):
        metrics[f"reduction_{name}_pct"] = reduction_pct(
            metrics[f"{name}_none"], metrics[f"{name}_gp"]
        )
        metrics[f"oracle_reduction_{name}_pct"] = reduction_pct(
            metrics[f"{name}_none"], metrics[f"{name}_oracle"]
        )
        for v in extra:
            metrics[f"{name}_{v}"] = per_run[v][name]
            metrics[f"reduction_{name}_{v}_pct"] = reduction_pct(
                metrics[f"{name}_none"], metrics[f"{name}_{v}"]
            )
    gp_red, oracle_red = metrics["reduction_l2_pct"], metrics["oracle_reduction_l2_pct"]
    metrics["gp_share_of_oracle_pct"] = (
        100.0 * gp_red / oracle_red if gp_red is not None and oracle_red else None
    )
    return metrics


def _batch_feedforward(
    predictor: Any, extra: Mapping[str, str | Path]
) -> tuple[list[str], list[Any]]:
    """The variants of one validation batch in their order (none, gp where there is a
    predictor, the ``extra`` predictor files, oracle) and the feedforward of each."""
    spec = {"none": None, "gp": predictor, "oracle": "oracle"}
    spec.update({v: load_feedforward_predictor(p) for v, p in extra.items()})
    variants = ["none"] + (["gp"] if predictor is not None else []) + list(extra) + ["oracle"]
    return variants, [spec[v] for v in variants]


def _flight_info(
    result: SimResult,
    plant: RigidBodyPlant,
    trajectory: Trajectory,
    traj_cfg: TrajectoryConfig,
    ctrl_cfg: ControlConfig,
    seed: int,
) -> dict[str, Any]:
    """What :func:`run_validation` flew, for its metrics: the trajectory, the controller,
    the loop settings, the seed and the plant's loop effects."""
    return {
        "gp_out_of_domain_fraction": result.info.get("gp_out_of_domain_fraction"),
        "n_samples": len(trajectory),
        "n_constant_velocity": int(trajectory.constant_velocity.sum()),
        "duration_s": trajectory.duration,
        "trajectory": asdict(traj_cfg),
        "control": asdict(ctrl_cfg),
        "simulation": {k: v for k, v in result.info.items() if isinstance(v, (int, float, str))},
        "seed": seed,
        "enabled_loop_effects": [e.name for e in plant.dynamic_effects + plant.sensor_effects],
    }


def _save_flights(
    result: SimResult, trajectory: Trajectory, traj_cfg: TrajectoryConfig, out: Path
) -> None:
    """Each variant's closed-loop log (``log_<variant>.npz``) and the Fig. 5 analogue."""
    out.mkdir(parents=True, exist_ok=True)
    for i, v in enumerate(result.labels):
        log = result.to_log({"trajectory": asdict(traj_cfg), "variant": v}, index=i)
        save_log(log, out / f"log_{v}.npz")
    plot_validation(result, trajectory, out / "fig_validation.png")


def run_validation(
    cfg: Mapping[str, Any],
    out_dir: str | Path,
    predictor_path: str | Path | None,
    *,
    extra_predictors: Mapping[str, str | Path] | None = None,
    twin_name: str | None = None,
    verbose: bool = True,
) -> dict[str, Any]:
    """Run none / gp / oracle on the twin, write metrics, logs and the Fig. 5 analogue.

    ``cfg`` needs ``twin`` and may set ``trajectory``, ``control``, ``sim`` and ``seed``
    (``conf/simulate.yaml``). ``out_dir`` receives ``metrics.json``, ``log_<variant>.npz``,
    ``fig_validation.png`` (and ``speed_sweep.json`` if ``sim.speed_sweep`` lists speeds).
    Without ``predictor_path`` (``.pt`` / ``.pt2`` / spec) only none and oracle run.

    ``extra_predictors`` (variant name -> predictor file) fly beside ``gp`` in the same batch,
    e.g. another predictor class, with the same noise. ``twin_name`` (the preset flown, e.g.
    ``napas_machine``) goes into the metrics as ``twin``.

    Returns the metrics: ``l2_*``, ``linf_*``, ``l2cv_*``, ``linfcv_*`` for ``* in none,
    gp, oracle`` and each extra variant [m] (gp ones None without a predictor), the
    reductions [%] (``reduction_l2_pct`` for gp, ``reduction_l2_<variant>_pct`` for an extra
    one; ``gp_share_of_oracle_pct``), trajectory and run info.
    """
    out = Path(out_dir)
    if cfg is None or cfg.get("twin") is None:
        raise NapasError("run_validation: the config has no 'twin' section")
    traj_cfg = config_section(cfg, "trajectory", TrajectoryConfig)
    ctrl_cfg = config_section(cfg, "control", ControlConfig)
    sim_cfg = config_section(cfg, "sim", SimConfig)
    seed = whole_number(cfg.get("seed", 0) or 0, "seed", "run_validation")
    twin = build_twin(cfg["twin"])
    controller = build_controller(ctrl_cfg)
    trajectory = build_trajectory(traj_cfg, ctrl_cfg.fs)
    predictor, extra = _load_predictors(predictor_path, extra_predictors, verbose)
    with torch_threads(sim_cfg.threads):
        plant = sim_plant(twin, sim_cfg)
        variants, feedforward = _batch_feedforward(predictor, extra)
        result = simulate(
            trajectory,
            controller,
            plant,
            feedforward=feedforward,
            seed=seed,
            shared_noise=True,
            z_reference=traj_cfg.z_reference,
            options=sim_cfg.loop_options(),
        )
        result.labels = list(variants)  # two predictors would both be labelled "gp"
        per_run = {v: z_error_metrics(result, i) for i, v in enumerate(variants)}
        metrics = _error_metrics(per_run, list(extra))
        metrics.update(
            {
                "units": "m (errors), % (reductions)",
                "variants": variants,
                "gp_ran": predictor is not None,
                "predictor": None if predictor_path is None else str(predictor_path),
                "extra_predictors": {v: str(p) for v, p in extra.items()},
                "twin": twin_name,
                **_flight_info(result, plant, trajectory, traj_cfg, ctrl_cfg, seed),
            }
        )
        if predictor is None:
            metrics["gp_skipped_reason"] = "no predictor file given (predictor=null)"
        _save_flights(result, trajectory, traj_cfg, out)
        if sim_cfg.speed_sweep:
            metrics["speed_sweep"] = _write_speed_sweep(
                twin, controller, traj_cfg, sim_cfg, seed, out
            )
        atomic_write_json(out / "metrics.json", metrics)
        if verbose:
            print(validation_table(metrics))
        return metrics


def _load_predictors(
    predictor_path: str | Path | None,
    extra_predictors: Mapping[str, str | Path] | None,
    verbose: bool,
) -> tuple[Any, dict[str, str | Path]]:
    """The validation's feedforward predictor (None without a path) and its extra ones,
    whose names must not clash with the fixed variants."""
    extra = dict(extra_predictors or {})
    clash = sorted(set(extra) & {*VARIANTS, "comp"})
    if clash:
        raise NapasError(f"run_validation: extra_predictors may not be named {clash}")
    predictor = None if predictor_path is None else load_feedforward_predictor(predictor_path)
    if predictor_path is None and verbose:
        print(
            "simulate: no predictor given (predictor=null): running feedforward none and oracle only"
        )
    return predictor, extra


def _write_speed_sweep(
    twin: Twin,
    controller: StageController,
    traj_cfg: TrajectoryConfig,
    sim_cfg: SimConfig,
    seed: int,
    out: Path,
) -> list[dict[str, float]]:
    """The uncompensated z error at each of ``sim.speed_sweep``'s speeds, written to
    ``speed_sweep.json``."""
    rows = speed_sweep(twin, controller, traj_cfg, sim_cfg.speed_sweep, seed=seed, sim=sim_cfg)
    atomic_write_json(out / "speed_sweep.json", rows)
    return rows


def validation_table(metrics: Mapping[str, Any]) -> str:
    """Markdown table in the layout of paper Tables 2-3 (um and %)."""

    def um(value: Any) -> str:
        return "-" if value is None else f"{1e6 * value:.3g}"

    def pct(value: Any) -> str:
        return "-" if value is None else f"{value:.1f} %"

    rows = [
        "| z error | no compensation | GP feedforward | oracle | reduction (GP) | reduction (oracle) |",
        "|---|---|---|---|---|---|",
    ]
    for label, key, red in (
        ("l2/sqrt(N), whole [um]", "l2", "reduction_l2_pct"),
        ("l_inf, whole [um]", "linf", "reduction_linf_pct"),
        ("l2/sqrt(N), const. velocity [um]", "l2cv", "reduction_l2cv_pct"),
        ("l_inf, const. velocity [um]", "linfcv", "reduction_linfcv_pct"),
    ):
        rows.append(
            f"| {label} | {um(metrics.get(f'{key}_none'))} | {um(metrics.get(f'{key}_gp'))} | "
            f"{um(metrics.get(f'{key}_oracle'))} | {pct(metrics.get(red))} | "
            f"{pct(metrics.get(f'oracle_reduction_{key}_pct'))} |"
        )
    share = metrics.get("gp_share_of_oracle_pct")
    if share is not None:
        rows.append(f"\nGP reduction of l2/sqrt(N) = {share:.1f} % of the oracle's reduction.")
    return "\n".join(rows)


def plot_validation(result: SimResult, trajectory: Trajectory, path: str | Path) -> Path:
    """Paper Fig. 5 analogue: x and y reference (position, velocity, 10 x acceleration) and
    the z error per feedforward, constant-velocity intervals shaded."""
    t = result.t
    fig, axes = plt.subplots(3, 1, figsize=(9.0, 7.5), sharex=True)
    cv = trajectory.constant_velocity
    edges = np.diff(np.r_[0, cv.astype(int), 0])
    spans = list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))
    for i, name in enumerate(("x", "y")):
        ax = axes[i]
        ax.plot(t, trajectory.pos[:, i], color="#C44E52", lw=1.2, label="position [m]")
        ax.plot(t, trajectory.vel[:, i], color="#333333", lw=1.0, label="velocity [m/s]")
        ax.plot(t, 10 * trajectory.acc[:, i], color="#55A868", lw=0.8, label="10 x acc. [m/s^2]")
        ax.set_ylabel(f"{name}_T^M reference")
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    colors = {"none": "#C44E52", "gp": "#55A868", "oracle": "#4C72B0"}
    labels = {"none": "no compensation", "gp": "GP feedforward", "oracle": "oracle (true F_dist)"}
    for i, name in enumerate(result.labels):
        error = result.error[i, :, 2].detach().cpu().numpy()
        axes[2].plot(
            t, 1e6 * error, color=colors.get(name, None), lw=0.7, label=labels.get(name, name)
        )
    axes[2].set_ylabel("z error [um]")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(loc="upper right", fontsize=7, ncol=3)
    for ax in axes:
        for start, stop in spans:
            ax.axvspan(t[start], t[min(stop, len(t) - 1)], color="#F2D06B", alpha=0.35, lw=0)
        ax.grid(True, lw=0.3)
    fig.suptitle("Closed-loop validation (paper Fig. 5 analogue); shaded: constant velocity")
    return save_figure(fig, path)


def speed_sweep(
    twin: Twin,
    controller: StageController,
    trajectory: TrajectoryConfig,
    speeds: Sequence[float],
    *,
    seed: int = 0,
    sim: SimConfig | None = None,
) -> list[dict[str, float]]:
    """Uncompensated z-error metrics vs scan speed ``vmax`` [m/s] (other bounds as given)."""
    sim = sim or SimConfig()
    speeds = [positive_number(v, f"speed_sweep[{i}] [m/s]", "sim") for i, v in enumerate(speeds)]
    plant = sim_plant(twin, sim)
    rows = []
    for speed in speeds:
        config = TrajectoryConfig(**{**asdict(trajectory), "vmax": float(speed)})
        traj, result = fly_trajectory(config, controller, plant, sim, seed)
        rows.append({"vmax": float(speed), "duration_s": traj.duration, **z_error_metrics(result)})
    return rows


def effect_z_error_change(
    twin: Twin,
    controller: StageController,
    trajectory: Trajectory,
    effects: Mapping[str, Any],
    *,
    seed: int = 0,
    z_reference: float = 0.0,
) -> dict[str, dict[str, float]]:
    """l2/sqrt(N) and l_inf of the z-error *change* when each effect is added, and the
    noise-only z error for comparison (same seed: same noise realisation) [m]."""
    plant = plant_from_twin(twin)
    base = simulate(trajectory, controller, plant, seed=seed, z_reference=z_reference)
    quiet = simulate(
        trajectory,
        controller,
        plant_from_twin(twin, noise=False),
        seed=seed,
        z_reference=z_reference,
    )
    noise = (base.error - quiet.error)[0, :, 2].numpy()
    out = {"noise": {"l2": float(np.sqrt(np.mean(noise**2))), "linf": float(np.abs(noise).max())}}
    for name, effect in effects.items():
        with_effect = plant_from_twin(twin, effects=[effect])
        result = simulate(trajectory, controller, with_effect, seed=seed, z_reference=z_reference)
        change = (result.error - base.error)[0, :, 2].detach().numpy()
        out[name] = {"l2": float(np.sqrt(np.mean(change**2))), "linf": float(np.abs(change).max())}
    return out
