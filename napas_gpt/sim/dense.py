"""The per-step closed loop in torch: the fallback when the fixed-point passes do not contract.

It steps the rigid body, the controller state and every effect sample by sample, so it
needs no contraction (a large gain error or delay makes the fixed point of
:mod:`napas_gpt.sim.solver` diverge) and no linearity; it is ~100x slower. It is also the
reference the fast solver is tested against.
"""

from __future__ import annotations

import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import DTYPE, LoopState
from napas_gpt.sim.feedforward import evaluate_static, gp_inputs
from napas_gpt.sim.problem import LoopProblem, LoopSolution, effect_terms

__all__ = ["solve_dense"]

N_AXES = len(AXIS_NAMES)
Z = AXIS_NAMES.index("z")


class History:
    """The last ``length`` samples of the loop signals, for the effects' causal window."""

    def __init__(self, length: int) -> None:
        self.length = length
        self.position: list[Tensor] = []
        self.velocity: list[Tensor] = []
        self.acceleration: list[Tensor] = []
        self.command: list[Tensor] = []
        self.times: list[int] = []

    def push(self, k: int, q: Tensor, v: Tensor, acc: Tensor) -> None:
        for store, value in ((self.position, q), (self.velocity, v), (self.acceleration, acc)):
            store.append(value)
            del store[: -self.length]
        self.times.append(k)
        del self.times[: -self.length]

    def push_command(self, command: Tensor) -> None:
        self.command.append(command)
        del self.command[: -self.length]

    def state(self, t: Tensor, ts: float, with_command: bool) -> LoopState:
        # Pre-start samples repeat the first one (the stage rested before k = 0).
        pad = self.length - len(self.position)

        def window(store: list[Tensor]) -> Tensor:
            return torch.stack([store[0]] * pad + store, dim=1)

        if with_command:
            command = window(self.command)
        else:
            # The current command does not exist yet when the sensor is read: NaN makes a
            # sensor effect that (wrongly) uses it visible instead of silently acausal.
            nan = torch.full_like(self.position[-1], float("nan"))
            past = self.command[-(len(self.position) - 1) :] if len(self.position) > 1 else []
            first = self.command[0] if self.command else nan
            command = torch.stack([first] * pad + past + [nan], dim=1)
        times = torch.tensor([self.times[0]] * pad + self.times)
        return LoopState(
            t=t[times],
            position=window(self.position),
            velocity=window(self.velocity),
            acceleration=window(self.acceleration),
            command=command,
            ts=ts,
        )


def solve_dense(problem: LoopProblem) -> LoopSolution:
    """Reference per-step loop (module docstring): plant, controller, effects per sample."""
    plant, loop = problem.plant, problem.loop
    ts = loop.ts
    batch, n_samples, _ = problem.setpoint.shape
    masses = torch.as_tensor(plant.masses, dtype=DTYPE)
    b_q, b_v = ts**2 / (2.0 * masses), ts / masses
    a_c, b_c = loop.controller_a, loop.controller_b
    static_model = plant.static_disturbance
    dynamic, sensors = plant.dynamic_effects, plant.sensor_effects
    axes = torch.arange(N_AXES)
    z_index = torch.tensor([Z])

    def static_at(q: Tensor, k: int) -> Tensor:
        if static_model is None:
            return q.new_zeros(batch)
        return evaluate_static(static_model, gp_inputs(q[:, :2], problem.q_cm_true[:, k]))

    history = History(plant.history_samples(ts))
    s0, d0 = problem.setpoint[:, 0], problem.force[:, 0]
    if problem.initial_state == "rest":
        x0 = torch.zeros(batch, N_AXES, loop.n_states, dtype=DTYPE)
        x0 = x0.index_copy(2, torch.tensor([0]), problem.reference0.unsqueeze(-1))
    else:
        # Settled at k = 0, including the effects' force and measurement error there.
        s_eff, d_eff = s0, d0
        x0 = loop.equilibrium(s_eff, d_eff, axes)
        for _ in range(200):
            q0 = x0[..., 0]
            f_fb0 = loop.feedback(x0[..., 2:], s_eff - q0, axes)
            probe = History(history.length)
            probe.push(0, q0, x0[..., 1], torch.zeros_like(q0))
            probe.push_command(f_fb0 + problem.feedforward[:, 0])
            state0 = probe.state(problem.t, ts, with_command=True)
            f_eff0, g0 = (x[:, -1] for x in effect_terms(plant, state0))
            s_eff = s0 - g0
            d_eff = (d0 + f_eff0).index_add(-1, z_index, static_at(q0, 0).unsqueeze(-1))
            x_new = loop.equilibrium(s_eff, d_eff, axes)
            change = float((x_new - x0).detach().abs().max())
            x0 = x_new
            if change == 0.0:
                break
    q, v = x0[..., 0], x0[..., 1]
    x_c = x0[..., 2:].unsqueeze(-1)
    qs, vs, fbs, dists, effs, errs = [], [], [], [], [], []
    zero = torch.zeros_like(q)
    v_prev = v
    for k in range(n_samples):
        acc = (v - v_prev) / ts if k > 0 else zero
        history.push(k, q, v, acc)
        g = zero
        for effect in sensors:
            g = g + effect(history.state(problem.t, ts, with_command=False))[:, -1]
        error = problem.setpoint[:, k] - g - q
        f_fb = loop.feedback(x_c.squeeze(-1), error, axes)
        x_c = a_c @ x_c + (b_c * error.unsqueeze(-1)).unsqueeze(-1)
        history.push_command(f_fb + problem.feedforward[:, k])
        f_eff = zero
        if dynamic:
            state_k = history.state(problem.t, ts, with_command=True)
            for effect in dynamic:
                f_eff = f_eff + effect(state_k)[:, -1]
        f_dist = static_at(q, k)
        total = (f_fb + problem.force[:, k] + f_eff).index_add(-1, z_index, f_dist.unsqueeze(-1))
        qs.append(q), vs.append(v), fbs.append(f_fb), dists.append(f_dist)
        effs.append(f_eff), errs.append(g)
        v_prev = v
        q, v = q + ts * v + b_q * total, v + b_v * total
    return LoopSolution(
        q=torch.stack(qs, dim=1),
        v=torch.stack(vs, dim=1),
        f_fb=torch.stack(fbs, dim=1),
        f_dist=torch.stack(dists, dim=1),
        f_effects=torch.stack(effs, dim=1),
        measurement_error=torch.stack(errs, dim=1),
        info={"method": "dense", "passes": 1},
    )
