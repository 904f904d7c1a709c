"""Selection: the decision rule on the final fit, and the stages on a synthetic gap."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.gap.candidates import GainError, MagnetPitchRipple
from napas_gpt.gap.config import GapConfig, SignificanceSection
from napas_gpt.gap.core import replay_parts
from napas_gpt.gap.selection import attribute, decide
from napas_gpt.gap.signals import signals_from_log
from napas_gpt.gap.sim_model import build_sim_model
from napas_gpt.gap.terms import FittedCandidate


def _fitted(name="gain_error"):
    return [FittedCandidate(GainError(name=name), np.array([0.01]), {})]


@pytest.mark.parametrize(
    "fitted, explained, present, gap, top, n_selected, n_partial",
    [
        ([], 0.0, False, False, "none", 0, 0),
        ([], 0.0, True, True, "unexplained", 0, 0),
        (_fitted(), 0.3, True, True, "unexplained", 0, 1),  # < min_explained of a clear gap
        (_fitted(), 0.3, False, True, "gain_error", 1, 0),  # no clear held-out gap: kept
        (_fitted(), 0.9, True, True, "gain_error", 1, 0),
    ],
)
def test_decision_rule(fitted, explained, present, gap, top, n_selected, n_partial):
    present_h = np.array([present] + [False] * 5)
    min_explained = SignificanceSection().min_explained
    got, decision, selected, partial = decide(fitted, explained, present_h, gap, min_explained)
    assert got == top and len(selected) == n_selected and len(partial) == n_partial
    assert decision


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
