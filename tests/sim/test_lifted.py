"""napas_gpt.sim.lifted: the lifted loop equals python-control's forced_response and a
per-sample recursion."""

from __future__ import annotations

import control
import numpy as np
import torch

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.sim.lifted import LiftedLoop, closed_loop_matrices
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.profile import fourth_order_profile
from napas_gpt.sim.reference import Reference
from napas_gpt.sim.solver import LoopOptions

FS = 2000.0
TS = 1.0 / FS


def python_control_z(controller, mass, times, setpoint, force):
    """z position from python-control: P_d and C_d in feedback, zero initial state."""
    a, b, c, d = controller["z"].state_space()
    plant = control.ss(
        [[1.0, TS], [0.0, 1.0]], [[TS**2 / (2 * mass)], [TS / mass]], [[1, 0]], 0, TS
    )
    feedback = control.ss(a, b, c, d, TS)
    from_setpoint = control.feedback(plant * feedback, 1)
    from_force = control.feedback(plant, feedback)
    q = control.forced_response(from_setpoint, times, setpoint).outputs
    return q + control.forced_response(from_force, times, force).outputs


def test_matches_python_control_forced_response(controller):
    """No effects, no noise: z error equals forced_response of the same LTI loop (1e-9 rel)."""
    profile = fourth_order_profile(1e-3, 0.01, 0.5, 20.0, 1000.0, TS)
    _, z, vz, az, _, _, _ = profile.sample()
    n = len(z) + 2000
    pos = np.zeros((n, 6))
    pos[:, :2] = (0.05, 0.04)
    pos[: len(z), 2], pos[len(z) :, 2] = z, z[-1]
    vel, acc = np.zeros_like(pos), np.zeros_like(pos)
    vel[: len(z), 2], acc[: len(z), 2] = vz, az
    reference = Reference(
        t=np.arange(n) * TS,
        pos=pos,
        vel=vel,
        acc=acc,
        ts=TS,
        constant_velocity=np.zeros(n, dtype=bool),
        phase=np.zeros(n, dtype=np.int8),
    )
    force = np.zeros((n, 6))
    force[:, 2] = 0.8 * np.sin(2 * np.pi * 3.0 * reference.t)  # an exogenous z force [N]
    plant = RigidBodyPlant(masses=NAPAS_MASSES, gravity=9.81)
    # Without rigid-body feedforward z sags under gravity until the integrator catches up.
    result = simulate(
        reference,
        controller,
        plant,
        rigid_body=False,
        force_disturbance=force,
        options=LoopOptions(initial_state="rest"),
    )
    q_pc = (
        python_control_z(
            controller,
            NAPAS_MASSES[2],
            reference.t,
            pos[:, 2] - pos[0, 2],
            force[:, 2] - NAPAS_MASSES[2] * 9.81,
        )
        + pos[0, 2]
    )
    error_pc = pos[:, 2] - q_pc
    error = result.error[0, :, 2].numpy()
    assert np.abs(error_pc).max() > 1e-4  # a real transient, not a trivial zero
    assert np.max(np.abs(error - error_pc)) <= 1e-9 * np.max(np.abs(error_pc))


def test_lifted_filter_is_as_accurate_as_the_recursion(controller):
    """cm-scale setpoint, N-scale force: the lifted modal filter vs a long-double recursion."""
    a, b, c, d = (m[2] for m in closed_loop_matrices(controller, NAPAS_MASSES))
    n = 6000
    rng = np.random.default_rng(0)
    k = np.arange(n)
    setpoint = 0.03 + 0.02 * np.sin(k / 3000.0) + 1e-9 * rng.standard_normal(n)
    force = 3.0 * np.sin(2 * np.pi * 0.5 * k * TS) + 0.5 * rng.standard_normal(n)
    x = np.array([setpoint[0], 0, 0, 0, 0, 0], dtype=np.longdouble)
    a_l, b_l, c_l, d_l = (m.astype(np.longdouble) for m in (a, b, c, d))
    exact = np.empty((n, 3), dtype=np.longdouble)
    for i in range(n):
        u = np.array([setpoint[i], force[i]], dtype=np.longdouble)
        exact[i] = c_l @ x + d_l @ u
        x = a_l @ x + b_l @ u
    error_exact = (setpoint - exact[:, 0]).astype(np.float64)
    for block_length in (1, 32, 100):
        loop = LiftedLoop(controller, NAPAS_MASSES, block_length)
        y = loop.run(
            torch.as_tensor(setpoint).reshape(1, n, 1),
            torch.as_tensor(force).reshape(1, n, 1),
            torch.tensor([2]),
            "rest",
            torch.tensor([[setpoint[0]]], dtype=torch.float64),
        )[0, :, 0].numpy()
        assert np.abs((setpoint - y[:, 0]) - error_exact).max() < 1e-13
        assert np.abs(y[:, 2] - exact[:, 2].astype(np.float64)).max() < 1e-9 * 10
