"""Withheld-effect benchmark of the sim-to-real gap diagnosis (napas_gpt.gap).

For every case the twin ("real" machine) makes two closed-loop logs -- a training
trajectory and a *different* held-out trajectory -- with the case's effect switched on at
its default (realistic) magnitude, while the sim's learned static model lacks it:

* a static effect (magnet_pitch_ripple, frame_coupling, tilt_trend) is left out of the
  learned static model (the sim's "GP" is the twin's static disturbance without it: an
  ideal GP trained on data without that effect);
* a dynamic / sensor effect (eddy_damping, force_crosstalk, actuator_delay, gain_error,
  sensor_periodic_error) is added to the twin as a closed-loop plug-in
  (``napas_gpt.twin.loop_effects``), the sim has none;
* ``none``: nothing withheld; ``two_effects``: magnet_pitch_ripple + eddy_damping;
  ``out_of_library``: a floor vibration (z force 0.25 N at 1.7 Hz + 0.15 N at 4.3 Hz), not
  in the candidate library; ``jerk_force``: F_xy = +m 2 ms x jerk (a force *leading* the
  command, which no causal delay produces), also outside the library.

The machine runs the rigid-body feedforward plus the learned static model as GP
feedforward. The twin's air mounts sway (Ornstein-Uhlenbeck, 1 um / 2 s) so that the
coil/metrology pose varies within a log; with the twin's default 900 s drift the pose is
constant within a 10 s log and frame coupling is a constant force that no single log can
tell from a gain error (``--drift-time 900`` shows it).

The diagnosis sees only the logs and the learned model (never ``meta.twin_ground_truth``).
The logs come from the closed-loop simulator with the twin's effects as plug-ins; the
diagnosis re-simulates them with the same engine and the fitted candidates as plug-ins.

    python scripts/bench_gap.py                     # all cases, ~10 s logs
    python scripts/bench_gap.py --cases none,eddy_damping --quick
    python scripts/bench_gap.py --markdown bench_gap.md

The last line is ``attribution accuracy: <x>`` (correct cases / cases).

``--suite misspecified`` (:mod:`bench_gap_misspecified`) runs the cases whose truth lies
outside the diagnosis' model -- the main job's real exported GP (``--predictor``), a mass
error, coloured noise, a flexible mode, effects of other forms, combinations -- over
``--seeds`` seeds in a process pool, prints the per-case answers and, on the last line,
``misattribution <x>, false alarm <y>, secondary recall <z>, top-1 <w>``::

    python scripts/bench_gap.py --suite misspecified --predictor <run>/predictor/predictor.pt
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from napas_gpt.constants import CONTROL_RATE_HZ, NAPAS_MASS
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap import diagnose
from napas_gpt.sim.control import design_controller
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.trajectory import Trajectory, paper_validation_waypoints, xy_path
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin import loop_effects
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.plant import AirMountDrift, Twin, build_twin

ROOT = Path(__file__).resolve().parents[1]
STATIC = ("magnet_pitch_ripple", "frame_coupling", "tilt_trend")
DYNAMIC = (
    "eddy_damping",
    "force_crosstalk",
    "actuator_delay",
    "gain_error",
    "sensor_periodic_error",
)
LIBRARY = STATIC + DYNAMIC
#: case -> withheld effects.
CASES: dict[str, tuple[str, ...]] = {
    "none": (),
    **{name: (name,) for name in LIBRARY},
    "two_effects": ("magnet_pitch_ripple", "eddy_damping"),
    "out_of_library": ("floor_vibration",),
    "jerk_force": ("jerk_force",),
}
OUT_OF_LIBRARY = ("floor_vibration", "jerk_force")
TS = 1.0 / CONTROL_RATE_HZ
#: The twin's loop-effect plug-ins of the dynamic / sensor cases (default magnitudes).
PLUG_INS = {
    "eddy_damping": loop_effects.EddyDamping,
    "force_crosstalk": loop_effects.ForceCrosstalk,
    "actuator_delay": loop_effects.ActuatorDelay,
    "gain_error": loop_effects.GainError,
    "sensor_periodic_error": loop_effects.SensorPeriodicError,
}


def expected(case: str) -> str:
    """The right answer's label: an effect name, ``none``, ``unexplained`` or ``a+b``."""
    effects = CASES[case]
    if not effects:
        return "none"
    if any(e in OUT_OF_LIBRARY for e in effects):
        return "unexplained"
    return "+".join(effects)


def trajectories(quick: bool) -> tuple[Trajectory, Trajectory]:
    """Training and held-out trajectories (different paths and speeds), ~10 s each."""

    def path(
        points: Any,
        vmax: float,
        amax: float,
        jmax: float,
        dmax: float,
        dwell: float,
        lead: tuple[float, float],
    ) -> Trajectory:
        return xy_path(
            np.asarray(points),
            vmax,
            amax,
            jmax,
            dmax,
            TS,
            dwell=dwell,
            lead_in=lead[0],
            lead_out=lead[1],
        )

    if quick:
        # Short, but each path still has x, y and diagonal moves: a static map needs 2-D
        # coverage to generalise to another path.
        corners = [[0.015, 0.015], [0.055, 0.015], [0.055, 0.055], [0.015, 0.02]]
        held = [[0.03, 0.08], [0.09, 0.08], [0.09, 0.04], [0.05, 0.06]]
        return (
            path(corners, 0.06, 0.6, 12.0, 600.0, 0.3, (0.3, 0.3)),
            path(held, 0.05, 0.6, 12.0, 600.0, 0.3, (0.3, 0.3)),
        )
    held = [[0.03, 0.08], [0.09, 0.08], [0.09, 0.03], [0.03, 0.03], [0.06, 0.06]]
    return (
        path(paper_validation_waypoints(), 0.05, 0.5, 10.0, 500.0, 1.0, (1.0, 1.0)),
        path(held, 0.04, 0.5, 10.0, 500.0, 0.4, (0.5, 0.5)),
    )


def make_twin(drift_time: float = 2.0) -> Twin:
    twin = build_twin(twin_config())
    twin.drift = AirMountDrift(correlation_time=float(drift_time))
    return twin


@dataclass
class Case:
    """Two logs of one case and the sim's learned static model."""

    name: str
    train: ClosedLoopLog
    heldout: ClosedLoopLog
    learned: Any  # numpy w (T x 8) -> F_z (T,)
    simulator: str


def _exogenous_force(effects: tuple[str, ...], traj: Trajectory) -> np.ndarray | None:
    force = np.zeros((len(traj), 6))
    t = np.arange(len(traj)) * TS
    if "floor_vibration" in effects:
        force[:, 2] += 0.25 * np.sin(2 * np.pi * 1.7 * t + 0.3) + 0.15 * np.sin(
            2 * np.pi * 4.3 * t + 1.1
        )
    if "jerk_force" in effects:
        force[:, :2] += NAPAS_MASS * 2e-3 * traj.jerk
    return force if np.any(force) else None


def make_case(
    name: str,
    *,
    quick: bool = False,
    seed: int = 0,
    drift_time: float = 2.0,
) -> Case:
    """Simulate the two logs of case ``name`` (module docstring)."""
    effects = CASES[name]
    twin = make_twin(drift_time)
    learned_names = [n for n in twin.static_effects if n not in effects]

    def learned(w: np.ndarray) -> np.ndarray:
        return twin.static_disturbance(np.asarray(w), only=learned_names).numpy()

    def learned_torch(w: torch.Tensor) -> torch.Tensor:
        return twin.static_disturbance(w, only=learned_names)

    train_traj, held_traj = trajectories(quick)
    controller = design_controller()
    logs = []
    for i, traj in enumerate((train_traj, held_traj)):
        force = _exogenous_force(effects, traj)
        plant = plant_from_twin(twin, effects=[PLUG_INS[e]() for e in effects if e in PLUG_INS])
        result = simulate(
            traj,
            controller,
            plant,
            feedforward=learned_torch,
            seed=seed * 100 + 10 + i,
            force_disturbance=None if force is None else torch.as_tensor(force)[None],
        )
        log = result.to_log()
        log.source = f"<{name} {'train' if i == 0 else 'heldout'}>"
        logs.append(log)
    return Case(name, logs[0], logs[1], learned, "napas_gpt.sim.loop")


def judge(case: str, report: Any) -> bool:
    want = expected(case)
    if "+" in want:
        return set(want.split("+")) <= set(report.selected)
    return report.top_effect == want


def confusion_matrix(rows: list[dict[str, Any]]) -> str:
    """Markdown confusion matrix: true label (rows) x predicted top effect (columns)."""
    labels = ["none", *LIBRARY, "unexplained"]
    counts: dict[tuple[str, str], int] = {}
    for r in rows:
        if "+" in r["expected"]:
            continue
        counts[(r["expected"], r["top"])] = counts.get((r["expected"], r["top"]), 0) + 1
    true_labels = [lab for lab in labels if any(r["expected"] == lab for r in rows)]
    short = {lab: lab.replace("_", " ") for lab in labels}
    lines = ["| true \\ predicted | " + " | ".join(short[c] for c in labels) + " |"]
    lines.append("|---|" + "---:|" * len(labels))
    for t in true_labels:
        cells = [str(counts.get((t, p), 0) or ".") for p in labels]
        lines.append(f"| {short[t]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main_misspecified(args: argparse.Namespace) -> None:
    """The misspecification suite (module docstring)."""
    from concurrent.futures import ProcessPoolExecutor

    import bench_gap_misspecified as mis

    if args.predictor is None or not Path(args.predictor).is_file():
        raise SystemExit(
            "bench_gap --suite misspecified: --predictor must name the main job's exported GP "
            "(python scripts/reproduce.py writes <run>/predictor/predictor.pt)"
        )
    names = [c.strip() for c in (args.cases or ",".join(mis.CASES)).split(",") if c.strip()]
    unknown = sorted(set(names) - set(mis.CASES))
    if unknown:
        raise SystemExit(f"unknown case(s) {unknown}; expected {list(mis.CASES)}")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = [(n, s, str(args.predictor), args.quick) for s in seeds for n in names]
    print(
        f"bench_gap misspecified: {len(names)} cases x {args.seeds} seeds | "
        f"{'quick' if args.quick else 'full'} logs | {args.workers} workers | "
        f"torch {torch.__version__} | {os.cpu_count()} cpus | load avg {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    results = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for r in pool.map(mis.run_case, jobs):
            results.append(r)
            print(
                f"{r.case:22s} seed {r.seed} top {r.top:22s} selected "
                f"{','.join(r.selected) or '-':40s} generic {','.join(r.generic) or '-':40s} "
                f"shrink {r.shrink:6.1f} % diagnosis {r.diag_s:5.1f} s sim {r.sim_s:4.1f} s",
                flush=True,
            )
    text = mis.confusion(results) + "\n"
    print()
    print(text)
    if args.markdown is not None:
        from napas_gpt.io import atomic_write_text

        atomic_write_text(args.markdown, text)
    worst = max((r.diag_s for r in results), default=math.nan)
    median = float(np.median([r.diag_s for r in results])) if results else math.nan
    print(f"diagnosis time: median {median:.1f} s, slowest {worst:.1f} s")
    sc = mis.scores(results)
    projections = [r.projection for r in results if r.projection]
    if projections:
        print(
            "cross-axis crosstalk (k F cos(2 pi x / p)): share of its z force a constant "
            f"crosstalk represents, R^2 of the fit on the training log "
            f"{np.median([p['train'] for p in projections]):.3f}, of that fit on the held-out "
            f"log {np.median([p['transfer'] for p in projections]):.3f} (median over its runs)"
        )
    print(
        "library cases whose truth the report says it cannot tell from the per-log map and "
        f"offset (not counted as top-1): {sc['top1_cannot_tell']:.3f}"
    )
    print(
        f"misattribution {sc['misattribution']:.3f}, false alarm {sc['false_alarm']:.3f}, "
        f"secondary recall {sc['secondary_recall']:.3f}, top-1 {sc['top1']:.3f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", choices=("library", "misspecified"), default="library")
    parser.add_argument("--predictor", type=Path, default=None, help="exported GP (misspecified)")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per case (misspecified)")
    parser.add_argument("--first-seed", type=int, default=0, help="first seed (misspecified)")
    parser.add_argument("--workers", type=int, default=2, help="processes (misspecified)")
    parser.add_argument("--cases", default=None, help="comma-separated case names")
    parser.add_argument("--quick", action="store_true", help="~3 s logs instead of ~10 s")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--drift-time", type=float, default=2.0, help="air-mount sway time [s]")
    parser.add_argument("--markdown", type=Path, default=None, help="write the tables here")
    args = parser.parse_args()
    if args.suite == "misspecified":
        main_misspecified(args)
        return
    names = [c.strip() for c in (args.cases or ",".join(CASES)).split(",") if c.strip()]
    unknown = sorted(set(names) - set(CASES))
    if unknown:
        raise SystemExit(f"unknown case(s) {unknown}; expected {list(CASES)}")
    print(
        f"bench_gap: {len(names)} cases | {'quick' if args.quick else 'full'} logs | "
        f"torch {torch.__version__} | {os.cpu_count()} cpus | {platform.machine()} | "
        f"load avg {os.getloadavg()[0]:.2f}"
    )
    rows = []
    for name in names:
        t0 = time.perf_counter()
        case = make_case(name, quick=args.quick, seed=args.seed, drift_time=args.drift_time)
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        report = diagnose(case.train, case.heldout, static_model=case.learned)
        t_diag = time.perf_counter() - t0
        ok = judge(name, report)
        top_row = report.ranking[0]
        per_axis = report.details["shrink"]["per_axis"]
        main_axis = max(("x", "y", "z"), key=lambda a: per_axis[a]["force_rms_before"])
        rows.append(
            {
                "case": name,
                "expected": expected(name),
                "top": report.top_effect,
                "selected": report.selected,
                "ok": ok,
                "shrink": report.shrink_pct,
                "explained": report.details["explained_heldout_pct"],
                "best": f"{top_row['effect']} {top_row['explained_heldout_pct']:.0f} %",
                "diag_s": t_diag,
                "sim_s": t_sim,
                "samples": (len(case.train), len(case.heldout)),
                "simulator": case.simulator,
                "params": report.details["selected_params"],
                "axis": main_axis,
                "alternatives": [a["effect"] for a in report.details["alternatives"]],
                "force_before": per_axis[main_axis]["force_rms_before"],
                "force_after": per_axis[main_axis]["force_rms_after"],
                "error_before": per_axis[main_axis]["error_rms_before"],
                "error_after": per_axis[main_axis]["error_rms_after"],
            }
        )
        print(
            f"{name:22s} expected {expected(name):36s} top {report.top_effect:22s} "
            f"selected {','.join(report.selected) or '-':40s} shrink {report.shrink_pct:6.1f} % "
            f"{'OK ' if ok else 'BAD'} diagnosis {t_diag:5.1f} s (logs {len(case.train)} + "
            f"{len(case.heldout)} samples, sim {t_sim:4.1f} s, {case.simulator})",
            flush=True,
        )
    table = [
        "| case | expected | top effect | selected | also consistent | held-out explained % | "
        "shrink % | axis: f_eq rms before -> after [N] | error rms before -> after [um] | ok | "
        "diagnosis s |",
        "|---|---|---|---|---|---:|---:|---|---|:-:|---:|",
    ]
    for r in rows:
        table.append(
            f"| {r['case']} | {r['expected']} | {r['top']} | {', '.join(r['selected']) or '-'} | "
            f"{', '.join(r['alternatives']) or '-'} | {r['explained']:.0f} | {r['shrink']:.1f} | {r['axis']}: {r['force_before']:.3g} -> "
            f"{r['force_after']:.3g} | {1e6 * r['error_before']:.3g} -> {1e6 * r['error_after']:.3g} | "
            f"{'yes' if r['ok'] else 'NO'} | {r['diag_s']:.1f} |"
        )
    text = "\n".join(table) + "\n\n" + confusion_matrix(rows) + "\n"
    print()
    print(text)
    if args.markdown is not None:
        from napas_gpt.io import atomic_write_text

        atomic_write_text(args.markdown, text)
    worst = max((r["diag_s"] for r in rows), default=math.nan)
    print(f"slowest diagnosis: {worst:.1f} s; load avg at end {os.getloadavg()[0]:.2f}")
    accuracy = sum(r["ok"] for r in rows) / max(len(rows), 1)
    print(f"attribution accuracy: {accuracy:.3f}")


if __name__ == "__main__":
    main()
