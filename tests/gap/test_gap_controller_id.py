"""Controller- and rate-agnostic diagnosis: any LTI controller from meta.controller, else
identified from the log's error -> f_fb; the log's own sample rate (here 5 kHz)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import control
import numpy as np
import pytest
import scipy.signal

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.controller_meta import ControllerMeta
from napas_gpt.errors import NapasError
from napas_gpt.gap.controller_id import fit_arx, tail_vaf
from napas_gpt.gap.equivalent_force import compute_gap
from napas_gpt.gap.sim_model import build_sim_model, resimulate
from napas_gpt.gap.terms import exogenous_term
from napas_gpt.sim.control import controller_meta, design_controller
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.lti_controller import LTIAxisController, LTIStageController
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.testing import validation_move

FS = 5000.0


def _notch(f0: float, q: float, fs: float = FS) -> np.ndarray:
    return np.hstack(scipy.signal.iirnotch(f0, q, fs))


def _notched_stage(fs: float = FS) -> tuple:
    """The design at ``fs`` with a 2 kHz notch on every axis and a 150 Hz one on z."""
    design = design_controller(fs=fs)
    axes = []
    for name, axis, mass in zip(AXIS_NAMES, design.axes, design.masses):
        sections = [scipy.signal.tf2sos(axis.num, axis.den), _notch(2000.0, 5.0, fs)]
        if name == "z":
            sections.append(_notch(150.0, 2.0, fs))
        axes.append(LTIAxisController.from_sos(np.vstack(sections), fs, mass))
    return design, LTIStageController.of(axes, design.masses, description="design + notches")


def _with_meta(log, controller):
    meta = dict(log.meta)
    if controller is None:
        meta.pop("controller")
    else:
        meta["controller"] = controller
    return dataclasses.replace(log, meta=meta)


def _rms(x):
    return np.sqrt(np.nanmean(x**2, axis=0))


@pytest.fixture(scope="module")
def notched():
    """A 5 kHz log of the notched controller (the simulator writes its sos into the meta)
    with interferometer noise, and that noise as a re-simulation term."""
    design, stage = _notched_stage()
    traj = validation_move(
        np.array([[0.02, 0.02], [0.05, 0.04]]), 1 / FS, lead_in=0.2, lead_out=0.5
    )
    plant = RigidBodyPlant(position_noise=(5e-9,) * 3 + (5e-8,) * 3)
    result = simulate(traj, stage, plant, seed=0)
    noise = (result.q_meas - result.q)[0].numpy()
    return SimpleNamespace(
        design=design,
        stage=stage,
        log=result.to_log(),
        terms=[exogenous_term("noise", "measurement", noise, FS)],
    )


def _error_gap(log, model, terms):
    """The error-domain gap of ``log`` re-simulated on ``model`` + ``terms``, relative to
    the log's tracking error (rms per axis)."""
    gap = compute_gap(log, resimulate(log, model, terms), model.masses)
    return _rms(gap.error) / _rms(log.error)


def test_the_controller_response_matches_python_control():
    # The oracle: python-control's discrete tf of each section, evaluated section by section.
    _, stage = _notched_stage()
    f = np.logspace(-1, np.log10(0.499 * FS), 2000)
    z = np.exp(2j * np.pi * f / FS)
    for axis in stage.axes:
        oracle = np.ones(f.size, dtype=complex)
        for row in axis.coefficients:
            oracle *= control.tf(row[:3], row[3:], 1 / FS)(z)
        assert np.allclose(axis.frequency_response(f), oracle, rtol=1e-9, atol=0.0)
        # the tf form of the same controller agrees with control.tf of its polynomials
        tf = LTIAxisController.from_tf(axis.num, axis.den, FS, axis.mass)
        whole = control.tf(axis.num, axis.den, 1 / FS)(z)
        assert np.allclose(tf.frequency_response(f), whole, rtol=1e-5, atol=0.0)
    # crossover |C P| = 1 with the nominal mass: the design's (the notches are far above)
    assert stage.axes[0].bandwidth_hz == pytest.approx(9.5, rel=0.01)


def test_a_notch_at_high_rate_keeps_its_precision_as_sections():
    # At 20 kHz with notches at 2, 5 and 8 kHz the polynomial (tf) form loses ~1e-5 near
    # z = 1; the section cascade (what the engine runs for sos) keeps ~1e-9.
    fs = 20000.0
    design = design_controller(fs=fs).axes[2]
    sections = np.vstack(
        [scipy.signal.tf2sos(design.num, design.den)]
        + [_notch(f0, q, fs) for f0, q in ((2000.0, 5.0), (5000.0, 5.0), (8000.0, 3.0))]
    )
    sos = LTIAxisController.from_sos(sections, fs, design.mass)
    f = np.logspace(-1, np.log10(0.499 * fs), 2000)
    oracle = np.ones(f.size, dtype=complex)
    for row in sections:
        oracle *= control.tf(row[:3], row[3:], 1 / fs)(np.exp(2j * np.pi * f / fs))
    state_space = LTIAxisController.from_ss(*sos.state_space(), fs, design.mass)
    tf = LTIAxisController.from_tf(sos.num, sos.den, fs, design.mass)

    def error(axis):
        return np.max(np.abs(axis.frequency_response(f) / oracle - 1.0))

    assert error(sos) < 1e-8 and error(state_space) < 1e-8  # the realisation is exact
    assert error(tf) > 100 * error(sos)


def test_the_simulator_writes_the_coefficients(notched):
    meta = ControllerMeta.from_dict(notched.log.meta["controller"], "<log>")
    assert meta.coefficient_form == "sos" and meta.fs == FS
    assert meta.type == "design + notches"
    assert np.array_equal(np.asarray(meta.sos[2]), notched.stage.axes[2].coefficients)
    assert controller_meta(notched.stage) == meta


def test_meta_sos_is_used_exactly_and_the_gap_vanishes(notched):
    log = notched.log
    model = build_sim_model({}, log)  # fs null: the log's 5 kHz
    assert model.fs == FS and model.controller_source == "meta.controller sos"
    assert all(v > 99.999 for v in model.controller_fit.values())
    assert any("sos coefficients, used as given" in note for note in model.notes)
    # nothing withheld (the real noise replayed as a term): the error-domain gap vanishes
    assert np.all(_error_gap(log, model, notched.terms) < 1e-10)
    # the same log replayed with the design alone (the notches dropped) leaves a gap
    design_log = _with_meta(log, controller_meta(notched.design).to_dict())
    design_model = build_sim_model({}, design_log)
    assert design_model.controller_source == "sim"
    assert np.all(_error_gap(design_log, design_model, notched.terms) > 1e-4)  # 4e-4..2e-2


def test_without_meta_the_controller_is_identified(notched):
    log = _with_meta(notched.log, None)
    model = build_sim_model({}, log)
    assert model.controller_source == "identified"
    assert isinstance(model.controller, LTIStageController)
    assert set(model.controller_fit) == set(AXIS_NAMES)
    assert min(model.controller_fit.values()) > 99.0  # measured: > 99.99999 %
    note = next(n for n in model.notes if "identified" in n)
    assert "ARX order" in note and "fit" in note
    assert np.all(_error_gap(log, model, notched.terms) < 1e-5)  # measured ~2e-7
    # the identified controller is the logged one, where the log excites it
    f = np.logspace(0, 2, 50)
    for true, found in zip(notched.stage.axes, model.controller.axes):
        assert np.allclose(found.frequency_response(f), true.frequency_response(f), rtol=1e-3)


def test_identification_order_and_a_too_low_one(notched):
    log = _with_meta(notched.log, None)
    e, u = log.error[:, 2], log.f_fb[:, 2]  # z: design (4) + two notches (2 + 2)
    assert tail_vaf(*fit_arx(e, u, 8), e, u) > 99.9999
    assert tail_vaf(*fit_arx(e, u, 3), e, u) < 90.0
    with pytest.raises(NapasError, match=r"axis x from error -> f_fb \(fit [\d.]+ % < 90 %\)"):
        build_sim_model({"identify_order": 2}, log)


def test_a_log_without_meta_made_with_the_design_keeps_it(notched):
    # f_fb = C_design e exactly: the design itself is kept (identical numbers as before)
    design = notched.design
    log = _with_meta(notched.log, None)
    u = np.column_stack(
        [
            scipy.signal.lfilter(axis.num, axis.den, log.error[:, i])
            for i, axis in enumerate(design.axes)
        ]
    )
    model = build_sim_model({}, dataclasses.replace(log, f_fb=u))
    assert model.controller_source == "sim" and not isinstance(model.controller, LTIStageController)
    assert min(model.controller_fit.values()) > 99.99


def test_f_fb_unrelated_to_the_error_is_not_identifiable(notched):
    log = _with_meta(notched.log, None)
    rng = np.random.default_rng(3)
    noisy = dataclasses.replace(log, f_fb=rng.standard_normal(log.f_fb.shape), source="<noise>")
    with pytest.raises(NapasError) as err:
        build_sim_model({}, noisy)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(
        "<noise>: cannot identify the feedback controller on axis x from error -> f_fb (fit "
    )
    assert message.endswith("% < 90 %); put the controller in meta.controller (sos, tf or ss)")


def test_bad_coefficients_in_a_log_are_one_line_errors(notched):
    raw = notched.log.meta["controller"]
    nan = {**raw, "sos": [[[float("nan")] * 6]] * 6}
    with pytest.raises(NapasError, match=r"meta.controller.sos \(axis x\) row 0 must be finite"):
        build_sim_model({}, _with_meta(notched.log, nan))
    bad_shape = {**raw, "sos": raw["sos"][:5]}  # five axes
    with pytest.raises(NapasError, match="sos must be one entry or 6"):
        build_sim_model({}, _with_meta(notched.log, bad_shape))
    unstable = {**raw, "sos": [*raw["sos"][:5], [[1.0, 0.0, 0.0, 1.0, -1.5, 0.0]]]}
    with pytest.raises(NapasError, match=r"the controller of axis rz is unstable"):
        build_sim_model({}, _with_meta(notched.log, unstable))
    other_rate = {**raw, "fs": 2000.0}
    with pytest.raises(NapasError, match="meta.controller.fs 2000 Hz differs from the log's"):
        build_sim_model({}, _with_meta(notched.log, other_rate))


def test_rate_and_mismatch_options(notched):
    log = notched.log
    with pytest.raises(NapasError, match="sample_rate 5000 Hz differs from the sim's 2000 Hz"):
        build_sim_model({"fs": 2000.0}, log)
    assert build_sim_model({"fs": FS}, log).fs == FS
    # 'error' refuses a log whose controller is not the sim's design ...
    with pytest.raises(NapasError, match=r"another controller \(meta.controller.sos differs"):
        build_sim_model({"controller_mismatch": "error"}, log)
    with pytest.raises(NapasError, match="another controller .*fit"):
        build_sim_model({"controller_mismatch": "error"}, _with_meta(log, None))
    # ... and accepts the design written as coefficients
    design_sos = LTIStageController.of(list(notched.design.axes), notched.design.masses)
    as_tf = _with_meta(log, design_sos.controller_meta().to_dict())
    assert build_sim_model({"controller_mismatch": "error"}, as_tf).controller_source == (
        "meta.controller tf"
    )


def test_a_heldout_log_with_another_controller_is_refused(notched):
    model = build_sim_model({}, notched.log)
    same = dataclasses.replace(notched.log, source="<heldout>")
    resimulate(same, model)  # the same controller: fine
    other = _with_meta(same, controller_meta(notched.design).to_dict())
    with pytest.raises(NapasError, match="<heldout>: was made with another controller than"):
        resimulate(other, model)


def test_diagnose_runs_at_the_logs_rate_with_an_identified_controller(notched):
    from napas_gpt.gap import diagnose

    report = diagnose(_with_meta(notched.log, None))  # defaults: fs null, use_log
    sim = report.details["sim"]
    assert sim["controller"]["fs"] == FS
    assert sim["controller"]["bandwidth_hz"] == pytest.approx(9.5, rel=0.01)  # crossover
    assert any("controller identified" in note for note in sim["notes"])
    assert report.top_effect == "none"  # nothing withheld


def test_a_given_controller_that_does_not_fit_the_log_is_warned(notched):
    """Coefficients with twice the gain of the controller that made the log: used as given
    (the equivalent force does not need them), but said loudly, as an identified controller
    below identify_min_vaf would be refused."""
    raw = notched.log.meta["controller"]
    doubled = {
        **raw,
        "sos": [
            [[2 * c for c in sec[:3]] + list(sec[3:]) for sec in axis[:1]]
            + [list(sec) for sec in axis[1:]]
            for axis in raw["sos"]
        ],
    }
    model = build_sim_model({}, _with_meta(notched.log, doubled))
    assert any(n.startswith("WARNING: the log's meta.controller reproduces") for n in model.notes)
    plain = build_sim_model({}, notched.log)
    assert not any(n.startswith("WARNING") for n in plain.notes)


def test_design_settings_that_do_not_fit_the_log_are_warned():
    """A log flown with a 30 Hz design whose meta names the sim's 9.5 Hz settings: the sim's
    design is used (the settings match it) but the report says it does not fit the data."""
    traj = validation_move(
        np.array([[0.02, 0.02], [0.05, 0.04]]), 1 / FS, lead_in=0.2, lead_out=0.5
    )
    plant = RigidBodyPlant(position_noise=(5e-9,) * 3 + (5e-8,) * 3)
    log = simulate(traj, design_controller(30.0, fs=FS), plant, seed=0).to_log()
    claimed = _with_meta(log, controller_meta(design_controller(fs=FS)).to_dict())
    model = build_sim_model({"fs": FS}, claimed)
    assert model.controller_source == "sim"
    assert any(n.startswith("WARNING: the log's meta.controller reproduces") for n in model.notes)
    honest = _with_meta(log, controller_meta(design_controller(30.0, fs=FS)).to_dict())
    assert not any("WARNING" in n for n in build_sim_model({"fs": FS}, honest).notes)
