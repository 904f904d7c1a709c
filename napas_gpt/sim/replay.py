r"""Re-simulating a logged experiment (the machine's or the twin's) on a nominal plant.

Both solver methods are torch end to end, so ``result.error`` is differentiable w.r.t.
effect parameters made trainable with :meth:`~napas_gpt.effects.LoopEffect.trainable`
(``"fixed_point"`` through the unrolled passes, ``"dense"`` through the per-step loop).

This module does not import the twin: the gap diagnosis replays real logs through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.data.signals import runs_to_mask
from napas_gpt.effects import DTYPE, DynamicEffect, SensorEffect
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import StageController, controller_meta
from napas_gpt.sim.feedforward import evaluate_static, gp_inputs, predictor_function
from napas_gpt.sim.lifted import lifted_loop
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.problem import LoopProblem, LoopSolution, gravity_wrench, rigid_body_feedforward
from napas_gpt.sim.result import SimResult, loop_result
from napas_gpt.sim.solver import DEFAULT_OPTIONS, LoopOptions, solve

__all__ = ["replay"]

N_AXES = len(AXIS_NAMES)
Z = AXIS_NAMES.index("z")


def _replay_feedforward(
    feedforward: Any,
    log: ClosedLoopLog,
    controller: StageController,
    model: RigidBodyPlant,
    ref: Tensor,
    q_cm: Tensor,
    gravity: Tensor,
) -> tuple[Tensor, dict[str, Any]]:
    """The replay's feedforward wrench (1 x T x 6) [N, N m] and its record: the logged one,
    or ``m a_ref + m g`` from the logged reference's second difference (the design
    masses), with a predictor's learned z feedforward on top (``ref``, ``q_cm``: the log's
    reference and pose estimate, 1 x T x 6; ``gravity``: the model's gravity wrench)."""
    if isinstance(feedforward, str) and feedforward == "logged":
        return torch.as_tensor(log.f_ff, dtype=DTYPE).unsqueeze(0), {"type": "logged"}
    ts = 1.0 / log.sample_rate
    acc = np.zeros_like(log.ref)
    acc[1:-1] = (log.ref[2:] - 2.0 * log.ref[1:-1] + log.ref[:-2]) / ts**2
    acc_t = torch.as_tensor(acc, dtype=DTYPE).unsqueeze(0)
    u_ff = rigid_body_feedforward(acc_t, controller.masses, model, gravity)
    if isinstance(feedforward, str) and feedforward == "rigid_body":
        return u_ff, {"type": "rigid_body"}
    mean, _ = predictor_function(feedforward)
    f_hat = evaluate_static(mean, gp_inputs(ref[0, :, :2], q_cm[0]))
    u_ff = u_ff.index_add(-1, torch.tensor([Z]), -f_hat.reshape(1, len(log), 1))
    return u_ff, {"type": "rigid_body+gp"}


def _checked_where(log: ClosedLoopLog, controller: StageController, plant_model: Any) -> str:
    """The replay's name in messages; NapasError unless ``log`` is a gap-free log at the
    controller's rate and ``plant_model`` a :class:`RigidBodyPlant`."""
    if not isinstance(log, ClosedLoopLog):
        raise NapasError(f"replay: expected a ClosedLoopLog, got {type(log).__name__}")
    where = f"replay({log.source})"
    if not isinstance(plant_model, RigidBodyPlant):
        raise NapasError(
            f"{where}: plant_model must be a RigidBodyPlant (see RigidBodyPlant.nominal)"
        )
    fs = log.sample_rate
    if abs(fs - controller.fs) > 1e-9 * fs:
        raise NapasError(
            f"{where}: log sampled at {fs:g} Hz but the controller runs at {controller.fs:g} Hz"
        )
    for name in ("ref", "q_cm", "f_ff"):
        if not np.all(np.isfinite(getattr(log, name))):
            raise NapasError(f"{where}: '{name}' has NaN samples; replay needs a gap-free log")
    return where


def _replay_result(
    log: ClosedLoopLog,
    controller: StageController,
    problem: LoopProblem,
    solution: LoopSolution,
    t: np.ndarray,
    ff_info: dict[str, Any],
) -> SimResult:
    """The replay as a :class:`SimResult`: noise-free, so the measured pose is the position
    plus the sensor effects, and the log's pose estimate is the true one."""
    phase = log.meta.get("constant_velocity")
    return loop_result(
        problem,
        solution,
        t=t,
        ref=problem.setpoint,
        sensor_noise=None,
        q_cm=problem.q_cm_true,
        constant_velocity=runs_to_mask(phase if isinstance(phase, list) else [], len(t)),
        labels=["replay"],
        sample_rate=log.sample_rate,
        info=dict(solution.info),
        meta={
            "controller": controller_meta(controller).to_dict(),
            "feedforward": [ff_info],
            "replay_of": log.source,
            "twin_ground_truth": problem.plant.ground_truth,
        },
    )


def replay(
    log: ClosedLoopLog,
    controller: StageController,
    plant_model: RigidBodyPlant,
    *,
    feedforward: Literal["logged", "rigid_body"] | Any = "logged",
    extra_effects: Sequence[DynamicEffect | SensorEffect] = (),
    options: LoopOptions = DEFAULT_OPTIONS,
) -> SimResult:
    """Re-simulate ``log`` on a nominal model, without noise.

    The log's reference, its pose estimate ``q_cm`` (used as the model's true pose) and,
    with ``feedforward="logged"``, its feedforward wrench are the exogenous inputs.
    ``"rigid_body"`` recomputes ``m a_ref + m g`` from the logged reference (second
    difference); a predictor (file / loaded / callable) adds the learned z feedforward on
    top of that. ``plant_model`` is typically
    :meth:`RigidBodyPlant.nominal` (``static_model=`` the learned ``F_dist_hat`` as a plant
    term); ``extra_effects`` are candidate effects added to it. Compare ``result.error``
    with ``log.error``; with trainable effect parameters the comparison is differentiable.
    """
    where = _checked_where(log, controller, plant_model)
    model = RigidBodyPlant(
        masses=plant_model.masses,
        gravity=plant_model.gravity,
        static_disturbance=plant_model.static_disturbance,
        effects=list(plant_model.effects) + list(extra_effects),
        ground_truth=plant_model.ground_truth,
    )
    loop = lifted_loop(controller, model.masses, options.block_length, where)
    t = np.arange(len(log)) * (1.0 / log.sample_rate)
    ref = torch.as_tensor(log.ref, dtype=DTYPE).unsqueeze(0)
    q_cm = torch.as_tensor(log.q_cm, dtype=DTYPE).unsqueeze(0)
    gravity = gravity_wrench(model)
    u_ff, ff_info = _replay_feedforward(feedforward, log, controller, model, ref, q_cm, gravity)
    problem = LoopProblem(
        loop=loop,
        plant=model,
        setpoint=ref,
        force=u_ff - gravity,
        feedforward=u_ff,
        q_cm_true=q_cm,
        t=torch.as_tensor(t, dtype=DTYPE),
        initial_state=options.initial_state,
        reference0=ref[:, 0],
    )
    return _replay_result(log, controller, problem, solve(problem, options, where), t, ff_info)
