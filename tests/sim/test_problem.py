"""napas_gpt.sim.problem: what both closed-loop solvers share -- the loop signals an effect
sees (loop_state), the cached static disturbance (StaticCache), the summed effect terms
(effect_terms) and the rigid-body wrenches -- against independent numpy computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import DTYPE
from napas_gpt.sim.lifted import LiftedLoop
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.problem import (
    LoopProblem,
    StaticCache,
    effect_terms,
    gravity_wrench,
    loop_state,
    rigid_body_feedforward,
)
from napas_gpt.twin.loop_effects import ForceCrosstalk, GainError, SensorPeriodicError

B, T = 2, 7
Z = AXIS_NAMES.index("z")


def rand(*shape, seed=0, scale=1.0):
    gen = torch.Generator().manual_seed(seed)
    return scale * torch.randn(*shape, generator=gen, dtype=DTYPE)


@pytest.fixture(scope="module")
def problem(controller):
    """A LoopProblem on the real 2 kHz lifted loop with random exogenous signals."""
    plant = RigidBodyPlant()
    loop = LiftedLoop(controller, plant.masses, block_length=4)
    return LoopProblem(
        loop=loop,
        plant=plant,
        setpoint=rand(B, T, 6, seed=1, scale=1e-3),
        force=rand(B, T, 6, seed=2),
        feedforward=rand(B, T, 6, seed=3, scale=10.0),
        q_cm_true=rand(B, T, 6, seed=4, scale=1e-6),
        t=torch.arange(T, dtype=DTYPE) / controller.fs,
        initial_state="equilibrium",
        reference0=torch.zeros(B, 6, dtype=DTYPE),
    )


def test_loop_state_signals(problem, controller):
    """The state's acceleration is the backward difference (v[k] - v[k-1]) / Ts with 0 at
    the first sample, its command u_fb + u_ff, its times and Ts the problem's."""
    q, v, f_fb = rand(B, T, 6, seed=5), rand(B, T, 6, seed=6), rand(B, T, 6, seed=7)
    state = loop_state(problem, q, v, f_fb)
    ts = 1.0 / controller.fs
    vn = v.numpy()
    acc = np.zeros_like(vn)
    for k in range(1, T):
        acc[:, k] = (vn[:, k] - vn[:, k - 1]) / ts
    np.testing.assert_allclose(state.acceleration.numpy(), acc, rtol=1e-12, atol=0)
    assert np.count_nonzero(state.acceleration[:, 0].numpy()) == 0
    np.testing.assert_array_equal(state.command.numpy(), f_fb.numpy() + problem.feedforward.numpy())
    assert state.position is q and state.velocity is v
    assert state.t is problem.t and state.ts == pytest.approx(ts, rel=1e-15)
    assert state.batch == B


class CountingModel:
    """A static disturbance that records the rows it is asked for."""

    def __init__(self):
        self.rows: list[torch.Tensor] = []

    def __call__(self, w):
        self.rows.append(w.clone())
        return 3.0 * w[..., 0] - 2.0 * w[..., 1] + 1e6 * w[..., 2 + Z]


def expected_static(q, q_cm):
    """The model above at w = [x, y, q_cm], in numpy."""
    q, q_cm = q.numpy(), q_cm.numpy()
    return 3.0 * q[..., 0] - 2.0 * q[..., 1] + 1e6 * q_cm[..., Z]


def test_static_cache_without_a_model_is_zero():
    cache = StaticCache(None, torch.zeros(B, T, 6, dtype=DTYPE))
    out = cache(rand(B, T, 6))
    assert out.shape == (B, T) and torch.count_nonzero(out) == 0 and cache.evaluations == 0


def test_static_cache_reevaluates_only_when_x_y_change():
    """F_dist at w = [x, y, q_cm_true]; a q whose x, y are unchanged (other axes may move)
    is served from the cache, new x, y are evaluated again."""
    model, q_cm = CountingModel(), rand(B, T, 6, seed=8, scale=1e-6)
    cache = StaticCache(model, q_cm)
    q = rand(B, T, 6, seed=9, scale=1e-2)
    first = cache(q)
    np.testing.assert_allclose(first.numpy(), expected_static(q, q_cm), rtol=1e-12)
    assert cache.evaluations == 1
    moved_z = q.clone()
    moved_z[..., 2:] += 1.0
    assert torch.equal(cache(moved_z), first) and cache.evaluations == 1
    moved_x = q.clone()
    moved_x[1, 3, 0] += 1e-3
    second = cache(moved_x)
    assert cache.evaluations == 2
    np.testing.assert_allclose(second.numpy(), expected_static(moved_x, q_cm), rtol=1e-12)
    assert second[1, 3] - first[1, 3] == pytest.approx(3e-3, rel=1e-9)


def test_static_cache_evaluates_identical_batch_elements_once():
    """Batch elements with the same inputs (feedforward variants on one noise realisation)
    go to the model once; each element still gets its own value."""
    model = CountingModel()
    q_cm = rand(1, T, 6, seed=10, scale=1e-6).expand(4, T, 6).clone()
    q_cm[3] += 1e-6  # element 3: another pose, so another input
    q = rand(1, T, 6, seed=11, scale=1e-2).expand(4, T, 6).clone()
    q[2, :, 1] += 1e-3  # element 2: another y
    q[:, :, 2] = torch.arange(4, dtype=DTYPE)[:, None]  # z differs everywhere: not an input
    cache = StaticCache(model, q_cm)
    out = cache(q)
    np.testing.assert_allclose(out.numpy(), expected_static(q, q_cm), rtol=1e-12)
    evaluated = torch.cat([w.reshape(-1, 8) for w in model.rows])
    assert evaluated.shape[0] == 3 * T  # elements 0 and 1 share one evaluation
    assert torch.equal(out[0], out[1]) and not torch.equal(out[0], out[2])


def test_static_cache_sees_an_in_place_change_of_x_y():
    """Changing x, y of the same tensor in place is a change of x, y."""
    model, q_cm = CountingModel(), torch.zeros(B, T, 6, dtype=DTYPE)
    cache = StaticCache(model, q_cm)
    q = rand(B, T, 6, seed=12, scale=1e-2)
    cache(q)
    q[..., 0] += 1e-3
    np.testing.assert_allclose(cache(q).numpy(), expected_static(q, q_cm), rtol=1e-12)


def test_effect_terms_sum_the_enabled_effects_of_each_kind(problem):
    """Forces of the enabled dynamic effects add; sensor errors add separately; an effect
    that is off contributes nothing (independent formulas of the twin's effects)."""
    plant = RigidBodyPlant(
        effects=[
            GainError(error=0.02, axes=["x", "z"]),
            ForceCrosstalk(x_to_z=0.1, y_to_z=-0.05),
            GainError(error=0.5, enabled=False),
            SensorPeriodicError(amplitude=2e-9, period=1e-6, axis="x", source_axis="y"),
            SensorPeriodicError(amplitude=1e-9, period=4e-7, axis="x", source_axis="z"),
        ]
    )
    q = rand(B, T, 6, seed=13, scale=1e-6)
    state = loop_state(problem, q, rand(B, T, 6, seed=14), rand(B, T, 6, seed=15))
    forces, errors = effect_terms(plant, state)
    u, qn = state.command.numpy(), q.numpy()
    f = np.zeros((B, T, 6))
    f[..., [0, 2]] += 0.02 * u[..., [0, 2]]
    f[..., 2] += 0.1 * u[..., 0] - 0.05 * u[..., 1]
    np.testing.assert_allclose(forces.numpy(), f, rtol=1e-12, atol=1e-15)
    e = np.zeros((B, T, 6))
    e[..., 0] = 2e-9 * np.sin(2 * np.pi * qn[..., 1] / 1e-6) + 1e-9 * np.sin(
        2 * np.pi * qn[..., 2] / 4e-7
    )
    np.testing.assert_allclose(errors.numpy(), e, rtol=1e-9, atol=1e-24)
    none_forces, none_errors = effect_terms(RigidBodyPlant(), state)
    assert torch.count_nonzero(none_forces) == 0 and torch.count_nonzero(none_errors) == 0


def test_gravity_wrench_is_the_plants_own_weight():
    """m_z g on z only, with the plant's mass and gravity (not the NAPAS constants)."""
    plant = RigidBodyPlant(masses=(1, 2, 3.5, 0.1, 0.2, 0.3), gravity=1.62)
    g = gravity_wrench(plant)
    assert g.dtype == DTYPE and g.shape == (6,)
    assert g.tolist() == pytest.approx([0, 0, 3.5 * 1.62, 0, 0, 0], rel=1e-15, abs=0)


@pytest.mark.parametrize("as_array", [False, True])
def test_rigid_body_feedforward_uses_the_design_masses(as_array):
    """m_design a_ref + m_design,z g e_z on every axis of a (B, T, 6) acceleration, for
    design masses other than the plant's (a list or a numpy array)."""
    plant = RigidBodyPlant(masses=(1, 2, 3.5, 0.1, 0.2, 0.3), gravity=1.62)
    design = [1.1, 2.2, 4.0, 0.15, 0.25, 0.35]
    if as_array:
        design = np.array(design)
    acc = rand(B, T, 6, seed=16)
    ff = rigid_body_feedforward(acc, design, plant, gravity_wrench(plant))
    expected = acc.numpy() * np.asarray(design)
    expected[..., Z] += 4.0 * 1.62
    assert ff.shape == (B, T, 6)
    np.testing.assert_allclose(ff.numpy(), expected, rtol=1e-13, atol=1e-13)
