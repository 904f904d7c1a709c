"""Fitted candidates as simulator plug-ins: theta . basis on the loop state, differentiable."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.effects import LoopState
from napas_gpt.gap.candidates import BUILTIN, EddyDamping, GainError
from napas_gpt.gap.signals import signals_from_log
from napas_gpt.gap.sim_model import build_sim_model, run_engine
from napas_gpt.gap.terms import (
    FittedCandidate,
    LinearForce,
    LinearSensorError,
    OnAxes,
    exogenous_term,
)


@pytest.fixture(scope="module")
def log(controller):
    log = synthetic_log(controller, noise=5e-9)
    log.q_cm[:] = 1e-6 * np.sin(np.arange(len(log))[:, None] / 500.0 + np.arange(6))
    return log


@pytest.fixture(scope="module")
def signals(log):
    return signals_from_log(log, NAPAS_MASSES)


def _state_of(signals, rows=None) -> LoopState:
    """A loop state holding the logged signals (the basis reads the same ones)."""
    rows = np.arange(len(signals)) if rows is None else np.asarray(rows)

    def t(x):
        return torch.as_tensor(x[rows], dtype=torch.float64)[None]

    return LoopState(
        t=torch.as_tensor(signals.t[rows], dtype=torch.float64),
        position=t(signals.q),
        velocity=t(signals.velocity),
        acceleration=torch.zeros(1, len(rows), 6, dtype=torch.float64),
        command=t(signals.f_cmd),
        ts=signals.ts,
    )


@pytest.mark.parametrize("name", tuple(BUILTIN))
def test_loop_term_is_theta_dot_basis_on_the_same_signals(name, signals):
    cand = BUILTIN[name]()
    nl = {k: 0.5 * (lo + hi) for k, (lo, hi) in cand.nonlinear_bounds().items()}
    basis = cand.basis(signals, nl)
    theta = np.random.default_rng(1).standard_normal(basis.columns.shape[2]) * 1e-3
    effect = FittedCandidate(cand, theta, nl).effect(signals)
    assert isinstance(effect, LinearSensorError if cand.enters == "measurement" else LinearForce)
    values = effect(_state_of(signals))[0].numpy()
    assert values.shape == (len(signals), 6)
    assert np.allclose(values, basis.evaluate(theta), rtol=1e-12, atol=1e-15)
    assert np.any(values != 0.0)


@pytest.mark.parametrize("name", ("actuator_delay", "eddy_damping", "magnet_pitch_ripple"))
def test_a_window_of_the_state_gives_the_same_rows(name, signals):
    """The dense fallback passes the last history_samples rows: same values, causally."""
    cand = BUILTIN[name]()
    nl = {k: 0.5 * (lo + hi) for k, (lo, hi) in cand.nonlinear_bounds().items()}
    basis = cand.basis(signals, nl)
    theta = np.full(basis.columns.shape[2], 1e-3)
    effect = FittedCandidate(cand, theta, nl).effect(signals)
    k = 1500
    window = np.arange(k - effect.history_samples(signals.ts) + 1, k + 1)
    last = effect(_state_of(signals, window))[0, -1].numpy()
    assert np.allclose(last, basis.evaluate(theta)[k], rtol=1e-12, atol=1e-15)


def test_replay_is_differentiable_in_a_fitted_dynamic_candidate(log, signals, controller):
    model = build_sim_model({"fs": controller.fs}, log)
    eddy = FittedCandidate(EddyDamping(cubic=()), np.array([20.0, 15.0, 8.0, 5.0]), {}).effect(
        signals
    )
    gain = FittedCandidate(GainError(), np.array([0.01]), {}).effect(signals)
    theta = eddy.term.theta.requires_grad_(True)
    result, _ = run_engine(log, model, [eddy, gain], signals)
    loss = (result.q_meas[..., 0] ** 2).sum() + (result.f_fb[..., 2] ** 2).sum()
    loss.backward()
    assert theta.grad is not None and torch.all(torch.isfinite(theta.grad))
    # the x damping drives x, and so the loss, and its gradient
    assert float(theta.grad[0].abs()) > 0.0
    assert gain.term.theta.grad is None  # not switched on: no gradient


def test_exogenous_term_follows_the_state_times(signals):
    values = np.arange(len(signals) * 6, dtype=float).reshape(-1, 6)
    term = exogenous_term("d", "force", values, signals.fs)
    rows = [10, 11, 12]
    assert np.array_equal(term(_state_of(signals, rows))[0].numpy(), values[rows])


def test_on_axes_holds_named_columns_at_zero_and_nests_to_one_wrapper(signals):
    """``zero`` columns vanish on every axis (log and loop forms); a restricted copy of a
    restricted copy is one wrapper with the common axes and both sets of held columns."""
    cand = BUILTIN["eddy_damping"]()
    names = cand.basis_names({})
    held = OnAxes(cand, range(6), zero=["damping_z"])
    full, part = cand.basis(signals, {}), held.basis(signals, {})
    j = names.index("damping_z")
    assert not np.any(part.columns[..., j])
    keep = [i for i in range(len(names)) if i != j]
    assert np.array_equal(part.columns[..., keep], full.columns[..., keep])
    theta = np.arange(1.0, len(names) + 1.0)
    values = FittedCandidate(held, theta, {}).effect(signals)(_state_of(signals))[0]
    assert np.allclose(values.numpy(), part.evaluate(theta), rtol=1e-12, atol=1e-12)
    nested = OnAxes(held, [0, 2], zero=["lift_z"])
    assert nested.inner is cand and nested.axes == (0, 2)
    assert nested.zero == ("damping_z", "lift_z") and nested.nonnegative == cand.nonnegative
    assert len({cand.cache_key, held.cache_key, nested.cache_key}) == 3


@pytest.mark.parametrize("name", ("eddy_damping", "actuator_delay", "magnet_pitch_ripple"))
def test_on_axes_is_the_candidate_with_zero_columns_elsewhere(name, signals):
    """OnAxes: the same basis on its axes, zero on the others (log and loop forms), the
    same name and parameters, another cache key."""
    cand = BUILTIN[name]()
    nl = {k: 0.5 * (lo + hi) for k, (lo, hi) in cand.nonlinear_bounds().items()}
    axes = [0, 1] if name != "magnet_pitch_ripple" else [2]
    restricted = OnAxes(cand, axes)
    assert restricted.name == cand.name and restricted.kind == cand.kind
    assert restricted.cache_key != cand.cache_key
    assert restricted.basis_names(nl) == cand.basis_names(nl)
    full, part = cand.basis(signals, nl), restricted.basis(signals, nl)
    others = [a for a in range(6) if a not in axes]
    assert np.array_equal(part.columns[:, axes], full.columns[:, axes])
    assert not np.any(part.columns[:, others])
    theta = np.full(full.columns.shape[2], 1e-3)
    values = FittedCandidate(restricted, theta, nl).effect(signals)(_state_of(signals))[0]
    assert np.allclose(values.numpy(), part.evaluate(theta), rtol=1e-12, atol=1e-15)
    assert not np.any(values.numpy()[:, others])
