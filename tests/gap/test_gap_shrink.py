"""Shrink: the held-out re-simulation, and fitted terms with which the sim's loop diverges."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.errors import LoopDiverged
from napas_gpt.gap.candidates import EddyDamping
from napas_gpt.gap.equivalent_force import compute_gap
from napas_gpt.gap.generic_candidates import Offset
from napas_gpt.gap.shrink import _resimulate_stable
from napas_gpt.gap.signals import signals_from_log
from napas_gpt.gap.sim_model import build_sim_model, resimulate
from napas_gpt.gap.terms import FittedCandidate, OnAxes


@pytest.fixture(scope="module")
def held(controller):
    log = synthetic_log(controller, noise=5e-9)
    model = build_sim_model({"fs": 2000.0}, log)
    sig = signals_from_log(log, NAPAS_MASSES)
    gap = compute_gap(log, resimulate(log, model), model.masses)
    return SimpleNamespace(log=log, signals=sig, gap=gap), model


def _eddy(dx: float, dz: float) -> FittedCandidate:
    # damping_x, damping_y, damping_z, lift_z [N s/m, N s^2/m^2]
    return FittedCandidate(EddyDamping(cubic=()), np.array([dx, dx, dz, 0.0]), {}, np.ones(4))


#: A 0.1 N z load from the start: the loop moves in z while its integrator takes it up.
LOAD = FittedCandidate(Offset(axes=("z",)), np.array([0.1]), {}, np.ones(1))


def test_a_runaway_loop_names_its_axes(held):
    """A z damping of 1e6 N s/m on the 9.4 kg stage at 2 kHz (c Ts / m >> 2) makes the
    sim's z loop run away; x and y (a passive 20 N s/m) stay."""
    (part, model) = held
    terms = [LOAD.effect(part.signals), _eddy(20.0, 1e6).effect(part.signals)]
    with pytest.raises(LoopDiverged) as info, pytest.warns(RuntimeWarning):
        resimulate(part.log, model, terms, part.signals)
    assert info.value.axes == ("z",)
    assert "diverges on z" in str(info.value)


def test_an_unstable_term_is_taken_off_the_axes_that_run_away(held):
    (part, model) = held
    result = SimpleNamespace(accepted=[LOAD, _eddy(20.0, 1e6)])
    with pytest.warns(RuntimeWarning, match="did not contract"):
        resim = _resimulate_stable(part, result, model)
    gap, terms, dropped, accepted = resim.gap, resim.terms, resim.diverging, resim.accepted
    assert dropped == {"eddy_damping": ["z"]} and resim.diverged is None and len(terms) == 2
    load, kept = accepted
    assert load is LOAD
    assert isinstance(kept.candidate, OnAxes) and 2 not in kept.candidate.axes
    # Its z parameters are dropped with the axis; the in-plane drag stays.
    assert kept.parameters()["damping_z"] == 0.0 and kept.parameter_std()["damping_z"] == np.inf
    assert kept.parameters()["damping_x"] == 20.0
    assert np.all(np.isfinite(gap.force[np.isfinite(part.gap.force)]))
    # A stable set is re-simulated as it is.
    stable = SimpleNamespace(accepted=[LOAD, _eddy(20.0, 40.0)])
    resim = _resimulate_stable(part, stable, model)
    assert resim.diverging == {} and resim.diverged is None and resim.accepted == stable.accepted
