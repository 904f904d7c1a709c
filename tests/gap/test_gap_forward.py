"""napas_gpt.gap.forward: the forward selection's reverse step (a real effect is carried back,
an absent one is not)."""

from __future__ import annotations

from napas_gpt.gap.candidates import ActuatorDelay, EddyDamping
from napas_gpt.gap.config import GapConfig
from napas_gpt.gap.core import replay_parts
from napas_gpt.gap.forward import Selection, _reverse_step
from napas_gpt.gap.ranking import rank_candidates
from napas_gpt.gap.selection import estimate_floors
from napas_gpt.gap.sim_model import build_sim_model


def test_the_reverse_step_carries_a_real_effect_back_and_not_an_absent_one(quick_case):
    """The two-way rule's reverse step (refit on the held-out part, score on the training
    part): the case's own eddy drag predicts the training log; a delay the stage does not
    have does not, beside the drag."""
    case = quick_case("eddy_damping")
    cfg = GapConfig()
    model = build_sim_model(cfg.sim, case.train, static_model=case.learned)
    parts = replay_parts(case.train, case.heldout, model, cfg)
    eddy, delay = EddyDamping(), ActuatorDelay()
    cache: dict = {}
    sig = cfg.attribution.significance
    _, nl = estimate_floors([eddy, delay], parts.train, parts.heldout, cfg.attribution.noise, cache)
    ranking = rank_candidates([eddy, delay], nl, parts.train, parts.heldout, sig, cache)
    both, floor = (parts.train, parts.heldout), float(ranking.stats_t.noise.sum())
    real = _reverse_step(eddy, Selection([], [], []), both, floor, cache)
    assert real["z_score"] > sig.z_critical and real["fraction_of_remaining"] > 0.9
    beside = Selection([eddy], [nl[eddy.name]], [])
    absent = _reverse_step(delay, beside, both, floor, cache)
    assert not absent["z_score"] > sig.z_critical
