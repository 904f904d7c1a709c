"""The misspecification suite of ``scripts/bench_gap.py`` (``--suite misspecified``).

Every case's "real" machine is harder than the diagnosis' model of it, on purpose:

* the learned static model is a real exported GP (``--predictor``: the main job's
  ``predictor/predictor.pt``), both as the machine's feedforward and as the sim's static
  model, so the GP's own residual along the path is in every z gap;
* the translator is ``MASS_ERROR`` heavier than the design mass the controller and the
  rigid-body feedforward use (a payload);
* the interferometers have coloured (low-pass) noise on top of the white noise, and one
  lightly damped flexible mode above the bandwidth shows in the measured position;

and on top of this background each case switches on effects (twin plug-ins in
:mod:`napas_gpt.twin.loop_effects`) whose *form differs* from their library candidate --
quadratic drag, a first-order amplifier lag, a commutation crosstalk from another axis, a
sensor error at another period -- or that no named candidate has (a slow thermal z drift,
a cable-slab spring), or library effects at their default form, alone and in combinations
of two and three.

Each case lists the named effects that count as right (``accept``): the library effect
nearest in physics to a misspecified form (eddy damping for quadratic drag, the delay for
an amplifier lag, ...) or nothing (``()``: only generic findings or ``unexplained`` are
right). ``truth`` lists, for combinations, the effects secondary recall looks for.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap import diagnose
from napas_gpt.gap.sim_model import static_model_from_predictor
from napas_gpt.sim.control import design_controller
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin import loop_effects, misspecified_effects
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.plant import AirMountDrift, build_twin

#: The payload: the real translator is this much heavier than the design mass.
MASS_ERROR = 0.03


@dataclass(frozen=True)
class MisCase:
    """One case: the effects switched on, what counts as right, what recall looks for."""

    effects: tuple[str, ...]
    accept: tuple[str, ...] = ()
    truth: tuple[str, ...] = ()
    library: bool = False
    notes: str = ""


def _plug_ins(seed: int) -> dict[str, Any]:
    """Effect name -> factory of the twin plug-in (the misspecified forms and the library's)."""
    le, me = loop_effects, misspecified_effects
    return {
        "eddy_damping": le.EddyDamping,
        "force_crosstalk": le.ForceCrosstalk,
        "actuator_delay": le.ActuatorDelay,
        "gain_error": le.GainError,
        "sensor_periodic_error": le.SensorPeriodicError,
        "quadratic_drag": me.QuadraticDrag,
        "amplifier_lag": me.AmplifierLag,
        "cross_axis_crosstalk": me.CrossAxisCrosstalk,
        "sensor_other_period": me.EncoderPeriodicError,
        "slow_drift": me.SlowForceDrift,
        "cable_spring": me.PositionDependentForce,
        "flexible_mode": me.FlexibleMode,
        "coloured_noise": lambda: me.ColouredSensorNoise(seed=seed),
    }


#: The background of every case (on top of the real GP and the mass error).
BACKGROUND = ("coloured_noise", "flexible_mode")

CASES: dict[str, MisCase] = {
    "null": MisCase(()),
    "slow_drift": MisCase(("slow_drift",), notes="thermal z force drift: generic only"),
    "cable_spring": MisCase(("cable_spring",), notes="x-y spring: generic only"),
    "quadratic_drag": MisCase(("quadratic_drag",), accept=("eddy_damping",)),
    "amplifier_lag": MisCase(("amplifier_lag",), accept=("actuator_delay",)),
    "cross_axis_crosstalk": MisCase(("cross_axis_crosstalk",), accept=("force_crosstalk",)),
    "sensor_other_period": MisCase(("sensor_other_period",), accept=("sensor_periodic_error",)),
    "eddy_damping": MisCase(("eddy_damping",), ("eddy_damping",), ("eddy_damping",), True),
    "force_crosstalk": MisCase(
        ("force_crosstalk",), ("force_crosstalk",), ("force_crosstalk",), True
    ),
    "actuator_delay": MisCase(("actuator_delay",), ("actuator_delay",), ("actuator_delay",), True),
    "gain_error": MisCase(("gain_error",), ("gain_error",), ("gain_error",), True),
    "drift_and_eddy": MisCase(("slow_drift", "eddy_damping"), ("eddy_damping",), ("eddy_damping",)),
    "two_library": MisCase(
        ("eddy_damping", "actuator_delay"),
        ("eddy_damping", "actuator_delay"),
        ("eddy_damping", "actuator_delay"),
    ),
    "three_library": MisCase(
        ("eddy_damping", "force_crosstalk", "actuator_delay"),
        ("eddy_damping", "force_crosstalk", "actuator_delay"),
        ("eddy_damping", "force_crosstalk", "actuator_delay"),
    ),
    "three_misspecified": MisCase(
        ("quadratic_drag", "cross_axis_crosstalk", "amplifier_lag"),
        ("eddy_damping", "force_crosstalk", "actuator_delay"),
        ("eddy_damping", "force_crosstalk", "actuator_delay"),
    ),
}


@dataclass
class MisResult:
    case: str
    seed: int
    top: str
    selected: list[str]
    per_axis: dict[str, str]
    generic: list[str]
    shrink: float
    diag_s: float
    sim_s: float
    missing_effects: list[str] = field(default_factory=list)
    #: Candidates the report says it cannot tell from the per-log map and offset.
    cannot_tell: list[str] = field(default_factory=list)
    #: Cases with the cross-axis crosstalk: :func:`crosstalk_projection` of its logs.
    projection: dict[str, float] = field(default_factory=dict)


def _logs(
    name: str, seed: int, predictor: str, quick: bool
) -> tuple[ClosedLoopLog, ClosedLoopLog, Any, list[str]]:
    from bench_gap import trajectories  # the suites share the two trajectories

    case = CASES[name]
    wanted = BACKGROUND + case.effects
    missing: list[str] = []
    twin = build_twin(twin_config())
    twin.drift = AirMountDrift(correlation_time=2.0)
    twin.mass = twin.mass * (1.0 + MASS_ERROR)
    twin.inertia = tuple(j * (1.0 + MASS_ERROR) for j in twin.inertia)
    learned = static_model_from_predictor(predictor)
    controller = design_controller()
    logs = []
    for i, traj in enumerate(trajectories(quick)):
        factories = _plug_ins(seed * 100 + 10 + i)
        effects = [factories[e]() for e in wanted]
        plant = plant_from_twin(twin, effects=effects)
        result = simulate(traj, controller, plant, feedforward=predictor, seed=seed * 100 + 10 + i)
        log = result.to_log()
        log.source = f"<{name} seed {seed} {'train' if i == 0 else 'heldout'}>"
        logs.append(log)
    return logs[0], logs[1], learned, missing


def crosstalk_projection(train: ClosedLoopLog, held: ClosedLoopLog) -> dict[str, float]:
    """How much of the cross-axis crosstalk's z force the library's constant crosstalk
    ``k_x F_x + k_y F_y`` can represent along these logs: ``train`` is the R^2 of its least-
    squares fit on the training log, ``transfer`` the R^2 of that fit on the held-out log.
    The twin's force is evaluated from the logged command and position (its defaults, as
    the case uses them); an upper bound on what ``force_crosstalk`` can be credited with."""
    effect = misspecified_effects.CrossAxisCrosstalk()
    k = 2.0 * np.pi / effect.pitch

    def columns_and_force(log: ClosedLoopLog) -> tuple[np.ndarray, np.ndarray]:
        u, q = log.f_fb + log.f_ff, log.q
        fz = effect.gain * (
            u[:, 0] * np.cos(k * q[:, 0] + effect.phase_x)
            + u[:, 1] * np.cos(k * q[:, 1] + effect.phase_y)
        )
        return u[:, :2], fz

    def r2(x: np.ndarray, f: np.ndarray, theta: np.ndarray) -> float:
        return float(1.0 - np.sum((f - x @ theta) ** 2) / np.sum(f**2))

    x_tr, f_tr = columns_and_force(train)
    theta = np.linalg.lstsq(x_tr, f_tr, rcond=None)[0]
    x_he, f_he = columns_and_force(held)
    return {"train": r2(x_tr, f_tr, theta), "transfer": r2(x_he, f_he, theta)}


def run_case(args: tuple[str, int, str, bool]) -> MisResult:
    """Simulate and diagnose one (case, seed) (a process-pool job)."""
    import time

    torch.set_num_threads(1)
    name, seed, predictor, quick = args
    t0 = time.perf_counter()
    train, held, learned, missing = _logs(name, seed, predictor, quick)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = diagnose(train, held, static_model=learned)
    t_diag = time.perf_counter() - t0
    per_axis = report.details["per_axis"]
    return MisResult(
        case=name,
        seed=seed,
        top=report.top_effect,
        selected=list(report.selected),
        per_axis={
            a: v["verdict"] + (":" + ",".join(v["effects"]) if v["effects"] else "")
            for a, v in per_axis.items()
        },
        generic=[f"{g['term']}@{g['axis']}" for g in report.details["generic_findings"]],
        shrink=report.shrink_pct,
        diag_s=t_diag,
        sim_s=t_sim,
        missing_effects=missing,
        cannot_tell=[p["a"] for p in report.details["confusion_pairs"] if p.get("nuisance")],
        projection=crosstalk_projection(train, held)
        if "cross_axis_crosstalk" in CASES[name].effects
        else {},
    )


def scores(results: list[MisResult]) -> dict[str, float]:
    """Misattribution, false alarm, secondary recall and top-1 (module docstring of bench_gap)."""
    wrong = nonnull = alarms = nulls = found = wanted = top_ok = top_n = told = 0
    for r in results:
        case = CASES[r.case]
        if not case.effects:
            nulls += 1
            alarms += bool(r.selected)
            continue
        nonnull += 1
        wrong += any(s not in case.accept for s in r.selected)
        if len(case.truth) > 1:
            wanted += len(case.truth)
            found += sum(t in r.selected for t in case.truth)
        if case.library:
            top_n += 1
            top_ok += r.top == case.truth[0]
            told += r.top != case.truth[0] and case.truth[0] in r.cannot_tell
    return {
        "top1_cannot_tell": told / max(top_n, 1),
        "misattribution": wrong / max(nonnull, 1),
        "false_alarm": alarms / max(nulls, 1),
        "secondary_recall": found / max(wanted, 1),
        "top1": top_ok / max(top_n, 1),
    }


def confusion(results: list[MisResult]) -> str:
    """Markdown: per case, how often each answer (selected set or verdict) came out."""
    lines = [
        "| case | accepted named effects | answers over seeds (selected effects or top) | generic findings |",
        "|---|---|---|---|",
    ]
    by_case: dict[str, list[MisResult]] = {}
    for r in results:
        by_case.setdefault(r.case, []).append(r)
    for name, rs in by_case.items():
        answers: dict[str, int] = {}
        generic: dict[str, int] = {}
        for r in rs:
            key = "+".join(r.selected) if r.selected else r.top
            answers[key] = answers.get(key, 0) + 1
            for g in r.generic:
                generic[g] = generic.get(g, 0) + 1
        text = ", ".join(f"{k} x{v}" for k, v in sorted(answers.items(), key=lambda kv: -kv[1]))
        gtext = ", ".join(f"{k} x{v}" for k, v in sorted(generic.items(), key=lambda kv: -kv[1]))
        accept = ", ".join(CASES[name].accept) or "(none)"
        lines.append(f"| {name} | {accept} | {text} | {gtext or '-'} |")
    return "\n".join(lines)


def workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def seeds_list(n: int) -> list[int]:
    return list(np.arange(n, dtype=int).tolist())
