"""From the diagnosis to the compensation feedforward, and its effect in closed loop."""

from __future__ import annotations

import pytest
import torch

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.export.pipeline import export_all
from napas_gpt.gap import diagnose
from napas_gpt.gap.compensation import (
    STATIC_REASON,
    compensation_from_report,
    effect_compensation,
    log_reference_signals,
)
from napas_gpt.sim.compensation import SENSOR_REASON, oracle_compensation
from napas_gpt.sim.control import design_controller
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.reference import Reference
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.testing import carrier_spec
from napas_gpt.testing import term_coefficient as _coef

M = NAPAS_MASSES


def test_fitted_parameters_map_to_cancelling_terms():
    # eddy_damping: columns -v_a (theta = c_a) and v_x^2 + v_y^2 (theta = c_L)
    terms, why = effect_compensation(
        "eddy_damping", {"damping_x": 20.0, "damping_z": 40.0, "lift_z": 10.0}, M
    )
    assert why is None
    assert _coef(terms, "x", {"vel_x": 1}) == 20.0 and _coef(terms, "z", {"vel_z": 1}) == 40.0
    assert _coef(terms, "z", {"vel_x": 2}) == -10.0 == _coef(terms, "z", {"vel_y": 2})
    terms, _ = effect_compensation("eddy_damping", {"damping_x": 2.0, "cubic_x": 300.0}, M)
    # F = -c_3 (v_x^2 + v_y^2) v_x: u = +c_3 (v_x^3 + v_y^2 v_x) along the reference
    assert _coef(terms, "x", {"vel_x": 3}) == 300.0 == _coef(terms, "x", {"vel_y": 2, "vel_x": 1})
    # force_crosstalk: column F_s,cmd, theta = k; the known command is m_s a_s,ref
    terms, _ = effect_compensation("force_crosstalk", {"z_from_x": 0.02, "z_from_y": -0.015}, M)
    assert _coef(terms, "z", {"acc_x": 1}) == pytest.approx(-0.02 * M[0])
    assert _coef(terms, "z", {"acc_y": 1}) == pytest.approx(0.015 * M[1])
    terms, _ = effect_compensation("actuator_delay", {"delay": 1e-3}, M, delay_axes=["y"])
    assert [t.axis for t in terms] == ["y"] and terms[0].coefficient == pytest.approx(M[1] * 1e-3)
    terms, _ = effect_compensation("gain_error", {"gain_error_z": 0.01}, M)
    assert _coef(terms, "z", {"acc_z": 1}) == pytest.approx(-0.01 / 1.01 * M[2])
    assert effect_compensation("sensor_periodic_error", {"cos_1_z_from_y": 1e-9}, M) == (
        [],
        SENSOR_REASON,
    )
    assert effect_compensation("magnet_pitch_ripple", {}, M) == ([], STATIC_REASON)


def test_diagnosed_crosstalk_compensation_reaches_the_oracle(bench, quick_case, tmp_path):
    """Fly, diagnose, compensate, export, fly again: the z error shrinks as with the truth."""
    case = quick_case("force_crosstalk")
    report = diagnose(case.train, case.heldout, static_model=case.learned)
    assert "force_crosstalk" in report.selected
    signals = log_reference_signals(case.train)
    diagnosed = compensation_from_report(report, signals)
    twin = bench.make_twin()
    plant = plant_from_twin(twin, effects=[bench.PLUG_INS["force_crosstalk"]()])
    controller = design_controller()
    oracle = oracle_compensation(plant, controller.masses, signals)
    paths = []
    for name, comp in (("diagnosed", diagnosed), ("oracle", oracle)):
        out = export_all(carrier_spec(comp), tmp_path / name, formats=["torchscript"], n_check=500)
        paths.append(str(out["torchscript"]))
    train_traj, _ = bench.trajectories(True)
    runs = simulate(
        Reference.from_trajectory(train_traj),
        controller,
        plant,
        feedforward=twin.static_disturbance,
        compensation=[None, *paths],
        batch=3,
        seed=110,
        shared_noise=True,
    )
    rms = (runs.ref[..., 2] - runs.q[..., 2]).pow(2).mean(-1).sqrt()
    none, diag, orac = (float(v) for v in rms)
    assert orac < 0.2 * none  # the oracle removes most of the crosstalk's z error
    assert none - diag >= 0.9 * (none - orac)  # measured: 100 % of the oracle's reduction
    assert runs.info["compensation_out_of_domain_fraction"] == 0.0
    assert torch.isfinite(runs.f_ff).all()
    k = [t.coefficient / -M[0] for t in diagnosed.terms if t.monomial == {"acc_x": 1}]
    assert k and k[0] == pytest.approx(0.02, rel=0.05)


def test_unidentified_parameters_are_not_compensated():
    from napas_gpt.gap.compensation import identified_parameters

    params = {"damping_x": 20.0, "damping_z": 49.6, "lift_z": -11.6, "delay": 1e-3}
    stds = {"damping_x": 0.002, "damping_z": 116.0, "lift_z": 7.83, "gone": float("inf")}
    out = identified_parameters(params, stds)
    assert out == {"damping_x": 20.0, "damping_z": 0.0, "lift_z": 0.0, "delay": 1e-3}
    assert identified_parameters({"k": 1.0}, {"k": float("inf")}) == {"k": 0.0}
