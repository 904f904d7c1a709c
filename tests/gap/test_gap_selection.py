"""Selection: the decision rule on the final fit, and the stages on a synthetic gap."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.gap.candidates import EddyDamping, GainError, MagnetPitchRipple
from napas_gpt.gap.config import GapConfig
from napas_gpt.gap.core import replay_parts
from napas_gpt.gap.selection import attribute
from napas_gpt.gap.signals import signals_from_log
from napas_gpt.gap.sim_model import build_sim_model
from napas_gpt.gap.terms import FittedCandidate


def test_stages_find_and_fit_a_gain_error(controller):
    """A 1 % z gain error of the 'real' stage: selected alone, its value recovered."""
    # An in-loop term reads the simulator's state; the signals only give it the rate.
    sig = signals_from_log(synthetic_log(controller), NAPAS_MASSES)
    truth = FittedCandidate(GainError(), np.array([0.01]), {}).effect(sig)
    real = synthetic_log(controller, seconds=3.0, noise=5e-9, terms=[truth])
    cfg = GapConfig()
    model = build_sim_model(cfg.sim, real)
    parts = replay_parts(real, None, model, cfg)
    result = attribute([MagnetPitchRipple(), GainError()], parts.train, parts.heldout)
    assert result.top_effect == "gain_error" and [f.name for f in result.selected] == ["gain_error"]
    assert result.steps[0]["accepted"] and result.steps[0]["candidate"] == "gain_error"
    assert result.selected[0].theta[0] == pytest.approx(0.01, rel=0.01)
    assert result.ranking[0].effect == "gain_error" and result.ranking[0].significant


@pytest.mark.parametrize("drag", (20.0, -20.0))
def test_eddy_damping_is_fitted_under_its_sign_constraint(controller, drag):
    """A passive drag (c > 0) is found with its value; an anti-damping (c < 0, a force
    along the velocity: no eddy current does that) is held at 0 and not named."""
    cand = EddyDamping(axes=("x", "y"), lift=False, cubic=())
    sig = signals_from_log(synthetic_log(controller), NAPAS_MASSES)
    truth = FittedCandidate(cand, np.array([drag, drag]), {}).effect(sig)
    real = synthetic_log(controller, seconds=3.0, noise=5e-9, terms=[truth])
    cfg = GapConfig()
    parts = replay_parts(real, None, build_sim_model(cfg.sim, real), cfg)
    result = attribute([cand, GainError()], parts.train, parts.heldout)
    eddy_steps = [s for s in result.steps if s["candidate"] == "eddy_damping"]
    if drag > 0:
        assert [f.name for f in result.selected] == ["eddy_damping"]
        assert result.selected[0].theta == pytest.approx([drag, drag], rel=0.02)
        assert "held_at_zero" not in eddy_steps[0]
    else:
        assert "eddy_damping" not in [f.name for f in result.selected]
        assert eddy_steps and eddy_steps[0]["held_at_zero"] == ["damping_x", "damping_y"]


def test_a_drag_that_is_not_linear_in_the_speed_is_fitted_with_its_cubic_term(controller):
    """F = -c v - c_3 v^3 on x and y (a drag that grows faster than the speed): both
    coefficients are recovered, on the in-plane axes only."""
    cand = EddyDamping(axes=("x", "y"), lift=False)
    assert cand.basis_names({}) == ["damping_x", "damping_y", "cubic_x", "cubic_y"]
    sig = signals_from_log(synthetic_log(controller), NAPAS_MASSES)
    theta = np.array([20.0, 20.0, 2e4, 2e4])
    truth = FittedCandidate(cand, theta, {}).effect(sig)
    real = synthetic_log(controller, seconds=3.0, noise=5e-9, terms=[truth])
    cfg = GapConfig()
    parts = replay_parts(real, None, build_sim_model(cfg.sim, real), cfg)
    result = attribute([cand, GainError()], parts.train, parts.heldout)
    assert [f.name for f in result.selected] == ["eddy_damping"]
    assert result.selected[0].theta == pytest.approx(theta, rel=0.05)
    assert EddyDamping(axes=("z",)).cubic == []  # z moves by its tracking error alone


def test_a_cubic_drag_the_speeds_cannot_fix_is_held_at_zero(controller):
    """A linear drag alone: the cubic term is not identified (one move, one top speed), so
    the final fit holds it at 0 and the linear damping keeps its own, smaller error."""
    cand = EddyDamping(axes=("x", "y"), lift=False)
    sig = signals_from_log(synthetic_log(controller), NAPAS_MASSES)
    truth = FittedCandidate(
        EddyDamping(axes=("x", "y"), lift=False, cubic=()), np.array([20.0, 20.0]), {}
    )
    real = synthetic_log(controller, seconds=3.0, noise=5e-9, terms=[truth.effect(sig)])
    cfg = GapConfig()
    parts = replay_parts(real, None, build_sim_model(cfg.sim, real), cfg)
    result = attribute([cand, GainError()], parts.train, parts.heldout)
    assert [f.name for f in result.selected] == ["eddy_damping"]
    fitted = result.selected[0]
    params, std = fitted.parameters(), fitted.parameter_std()
    assert params["cubic_x"] == 0.0 == params["cubic_y"]
    assert std["cubic_x"] == np.inf
    assert params["damping_x"] == pytest.approx(20.0, rel=0.02)
