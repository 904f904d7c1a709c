"""What a closed-loop solver is given and what it returns (shared by both solvers)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import DTYPE, LoopState
from napas_gpt.sim.feedforward import evaluate_static, gp_inputs
from napas_gpt.sim.lifted import LiftedLoop
from napas_gpt.sim.plant import RigidBodyPlant, StaticDisturbance

__all__ = [
    "LoopProblem",
    "LoopSolution",
    "StaticCache",
    "effect_terms",
    "gravity_wrench",
    "loop_state",
    "rigid_body_feedforward",
]

_Z = AXIS_NAMES.index("z")


@dataclass
class LoopProblem:
    """Everything a solver needs; exogenous inputs already combined."""

    loop: LiftedLoop
    plant: RigidBodyPlant
    setpoint: Tensor  # s_exo = r - n (B, T, 6)
    force: Tensor  # d_exo = u_ff + f_exo - m g e_z (B, T, 6)
    feedforward: Tensor  # u_ff (B, T, 6)
    q_cm_true: Tensor
    t: Tensor
    initial_state: str
    reference0: Tensor  # (B, 6) reference at k = 0 (for "rest")


@dataclass
class LoopSolution:
    q: Tensor
    v: Tensor
    f_fb: Tensor
    f_dist: Tensor
    f_effects: Tensor
    measurement_error: Tensor
    info: dict[str, Any]


def loop_state(problem: LoopProblem, q: Tensor, v: Tensor, f_fb: Tensor) -> LoopState:
    acc = torch.cat([torch.zeros_like(v[:, :1]), torch.diff(v, dim=1)], dim=1) / problem.loop.ts
    return LoopState(
        t=problem.t,
        position=q,
        velocity=v,
        acceleration=acc,
        command=f_fb + problem.feedforward,
        ts=problem.loop.ts,
    )


class StaticCache:
    """Re-evaluates ``F_dist`` only when the actual x, y changed (it is the expensive part).

    Batch elements with identical inputs (e.g. feedforward variants on one noise
    realisation, whose x, y do not depend on the z feedforward) are evaluated once.
    """

    def __init__(self, model: StaticDisturbance | None, q_cm_true: Tensor) -> None:
        self.model, self.q_cm_true = model, q_cm_true
        self._xy: Tensor | None = None
        self._value: Tensor | None = None
        self.evaluations = 0

    def __call__(self, q: Tensor) -> Tensor:
        if self.model is None:
            return q.new_zeros(q.shape[:-1])
        xy = q[..., :2]
        if self._xy is not None and torch.equal(xy, self._xy):
            return self._value  # type: ignore[return-value]
        w = gp_inputs(xy, self.q_cm_true)
        first: list[int] = []  # per batch element: the first element with the same inputs
        for b in range(w.shape[0]):
            same = next((a for a in sorted(set(first)) if torch.equal(w[a], w[b])), b)
            first.append(same)
        unique = sorted(set(first))
        values = evaluate_static(self.model, w[unique])
        self._value = values[[unique.index(a) for a in first]]
        self._xy = xy.clone()  # a view would follow an in-place change of the caller's q
        self.evaluations += 1
        return self._value


def effect_terms(plant: RigidBodyPlant, state: LoopState) -> tuple[Tensor, Tensor]:
    forces = torch.zeros_like(state.position)
    errors = torch.zeros_like(state.position)
    for effect in plant.dynamic_effects:
        forces = forces + effect(state)
    for effect in plant.sensor_effects:
        errors = errors + effect(state)
    return forces, errors


def gravity_wrench(plant: RigidBodyPlant) -> Tensor:
    """``m_z g e_z`` (6,) [N]: the weight of the plant's translator on z."""
    gravity = torch.zeros(len(AXIS_NAMES), dtype=DTYPE)
    gravity[_Z] = plant.masses[_Z] * plant.gravity
    return gravity


def rigid_body_feedforward(
    acc: Tensor, design_masses: Any, plant: RigidBodyPlant, gravity: Tensor
) -> Tensor:
    """``m a_ref + m g e_z`` (..., 6) with the controller's design masses [N, N m]."""
    masses = torch.as_tensor(design_masses, dtype=DTYPE)
    return acc * masses + gravity * (design_masses[_Z] / plant.masses[_Z])
