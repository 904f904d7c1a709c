"""The compensation feedforward spec, its evaluators and its export next to the GP."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from spec_helpers import make_spec, needs_cc

from napas_gpt.errors import NapasError
from napas_gpt.export import load_predictor, load_spec
from napas_gpt.export.compensation import (
    REF_SIGNALS,
    CompensationModule,
    CompensationSpec,
    CompensationTable,
    CompensationTerm,
    reference_compensation,
)
from napas_gpt.export.pipeline import compensation_parity_inputs, export_all, verify_artifact

V_X, A_Y, J_Z = REF_SIGNALS.index("vel_x"), REF_SIGNALS.index("acc_y"), REF_SIGNALS.index("jerk_z")


def make_tables() -> list[CompensationTable]:
    """A z table over the position (one unsupported corner) and an rx table over two
    other signals, both covering part of make_comp's box."""
    rng = np.random.default_rng(4)
    supported = np.ones((7, 5), bool)
    supported[6, 4] = False
    return [
        CompensationTable(
            "z", ("pos_x", "pos_y"), [-0.2, -0.3], [0.05, 0.1], rng.normal(size=(7, 5)),
            supported, "static_map_per_log",
        ),
        CompensationTable("rx", ("vel_x", "acc_y"), [0.0, -0.5], [0.1, 0.2], rng.normal(size=(3, 4))),
    ]  # fmt: skip


def make_comp(terms=None, **kw) -> CompensationSpec:
    rng = np.random.default_rng(3)
    low, high = -rng.uniform(0.1, 1.0, 24), rng.uniform(0.1, 1.0, 24)
    if terms is None:
        terms = [
            CompensationTerm("z", -0.188, {"acc_x": 1}, "force_crosstalk"),
            CompensationTerm("z", -10.0, {"vel_x": 2}, "eddy_damping"),
            CompensationTerm("x", 20.0, {"vel_x": 1}, "eddy_damping"),
            CompensationTerm("z", -0.9, {}, "gain_error"),
            CompensationTerm("rx", 0.3, {"jerk_y": 1, "pos_z": 2}, "test"),
        ]
    args = dict(
        terms=terms,
        ref_low=low,
        ref_high=high,
        clamp=[5.0, 5.0, 5.0, 1.0, 1.0, 1.0],
        not_compensable=[{"effect": "sensor_periodic_error", "reason": "a sensor error"}],
        metadata={"source": "test"},
    )
    args.update(kw)
    return CompensationSpec(**args)


@pytest.mark.parametrize(
    "term, message",
    [
        (CompensationTerm("q", 1.0, {"vel_x": 1}, "e"), "axis 'q'"),
        (CompensationTerm("z", 1.0, {"speed_x": 1}, "e"), "signal 'speed_x'"),
        (CompensationTerm("z", 1.0, {"vel_x": 0}, "e"), "power of vel_x"),
        (CompensationTerm("z", 1.0, {"vel_x": 1.5}, "e"), "power of vel_x"),
        (CompensationTerm("z", float("nan"), {"vel_x": 1}, "e"), "not finite"),
        (CompensationTerm("z", 1.0, {"vel_x": 3, "vel_y": 2}, "e"), "total degree 5"),
        ({"axis": "z", "coefficient": 1.0, "power": 2}, "unknown fields"),
    ],
)
def test_bad_terms_are_named_in_one_line(term, message):
    with pytest.raises(NapasError, match=message) as info:
        make_comp(terms=[CompensationTerm("x", 1.0, {"vel_x": 1}, "ok"), term])
    assert "compensation term 1" in str(info.value) and "\n" not in str(info.value)


def test_bad_box_and_clamp():
    low = np.zeros(24)
    with pytest.raises(NapasError, match="ref_low > ref_high for vel_x"):
        make_comp(ref_low=low + np.eye(24)[V_X], ref_high=low)
    with pytest.raises(NapasError, match="clamp must be > 0"):
        make_comp(clamp=[1, 1, 0, 1, 1, 1])
    with pytest.raises(NapasError, match="shape"):
        make_comp(ref_low=np.zeros(23))


def test_reference_evaluator_values_clamp_and_domain():
    comp = make_comp()
    ref = np.zeros((4, 24))
    ref[0, V_X] = 0.1
    ref[1, REF_SIGNALS.index("acc_x")] = 100.0  # far out of the box: clamped, flagged
    ref[2, A_Y] = 50.0  # out of the box on an unused signal: not flagged
    ref[3, J_Z] = np.nan
    u, ood = reference_compensation(comp, ref)
    expected = np.zeros((4, 6))
    expected[0, 0], expected[0, 2] = 2.0, -0.1 - 0.9
    expected[1, 2] = -5.0
    expected[2, 2] = -0.9
    np.testing.assert_allclose(u.numpy(), expected, rtol=1e-15, atol=1e-15)
    assert ood.tolist() == [False, True, False, True]


@pytest.mark.parametrize(
    "change, message",
    [
        ({"axis": "q"}, "axis 'q'"),
        ({"signals": ("pos_x", "speed")}, "signal 'speed'"),
        ({"signals": ("pos_x", "pos_x")}, "two different names"),
        ({"step": [0.1, 0.0]}, "step must be > 0"),
        ({"values": np.zeros((1, 3))}, "at least 2 x 2"),
        ({"values": np.full((2, 2), np.nan)}, "values has a non-finite value"),
        ({"supported": np.ones((3, 3), bool)}, "supported must be a"),
    ],
)
def test_bad_tables_are_named_in_one_line(change, message):
    table = dataclasses.replace(make_tables()[1], **change)
    with pytest.raises(NapasError, match=message) as info:
        make_comp(tables=[make_tables()[0], table])
    assert "compensation table 1" in str(info.value) and "\n" not in str(info.value)


def test_table_is_bilinear_holds_its_edges_and_flags_unsupported_cells():
    values = np.array([[0.0, 1.0], [2.0, 4.0], [6.0, 6.0]])
    supported = np.array([[True, True], [True, True], [True, False]])
    table = CompensationTable("z", ("pos_x", "pos_y"), [0.0, 0.0], [0.1, 0.2], values, supported)
    comp = make_comp(terms=[], tables=[table], ref_low=np.full(24, -1.0), ref_high=np.ones(24))
    ref = np.zeros((6, 24))
    x, y = REF_SIGNALS.index("pos_x"), REF_SIGNALS.index("pos_y")
    ref[:, [x, y]] = [[0.05, 0.1], [0.1, 0.2], [-0.5, 0.05], [0.9, 0.9], [0.05, -0.1], [0.15, 0.1]]
    u, ood = reference_compensation(comp, ref)
    # a cell centre (the mean of 0, 1, 2, 4); a supported node; x held at its edge; the
    # unsupported corner node (6, clamped to 5); y held; a cell a quarter unsupported
    np.testing.assert_allclose(u[:, 2].numpy(), [1.75, 4.0, 0.25, 5.0, 1.0, 4.5], rtol=1e-15)
    assert ood.tolist() == [False, False, False, True, False, True]
    fast_u, fast_ood = CompensationModule(comp)(torch.from_numpy(ref))
    np.testing.assert_allclose(fast_u.numpy(), u.numpy(), rtol=1e-15, atol=1e-15)
    assert torch.equal(fast_ood, ood)


def test_fast_module_matches_and_round_trips():
    comp = make_comp(tables=make_tables())
    ref = compensation_parity_inputs(comp, 2000, seed=1)
    u_ref, ood_ref = reference_compensation(comp, ref)
    u, ood = CompensationModule(comp)(torch.from_numpy(ref))
    assert torch.max(torch.abs(u - u_ref)) <= 1e-13 * torch.max(torch.abs(u_ref))
    assert torch.equal(ood, ood_ref) and 0.05 < float(ood.double().mean()) < 0.99
    back = CompensationSpec.from_dict(json.loads(json.dumps(comp.to_dict())))
    assert back.to_dict() == comp.to_dict()
    with pytest.raises(NapasError, match="format_version"):
        CompensationSpec.from_dict({**comp.to_dict(), "format_version": 9})
    old = {k: v for k, v in make_comp().to_dict().items() if k != "tables"}
    assert CompensationSpec.from_dict({**old, "format_version": 1}).tables == []


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[object, dict]:
    comp = make_comp(tables=make_tables())
    spec = dataclasses.replace(make_spec("linear_rbf_periodic", m=24), compensation=comp)
    out = tmp_path_factory.mktemp("comp_export")
    return spec, export_all(spec, out, n_check=2000)


def test_every_artifact_carries_the_compensation(exported):
    spec, result = exported
    artifacts = result.manifest["artifacts"]
    keys = [k for k in ("spec", "torchscript", "torch_export", "c_library") if k in result]
    assert len(keys) >= 3
    ref = compensation_parity_inputs(spec.compensation, 2000, seed=5)
    u_ref, ood_ref = reference_compensation(spec.compensation, ref)
    assert 0.01 < float(ood_ref.double().mean()) < 0.99
    for key in keys:
        assert artifacts[key]["compensation_parity_rel_error"] <= 1e-10, key
        loaded = load_predictor(result[key])
        assert loaded.has_compensation
        u, ood = loaded.compensation_checked(ref)
        np.testing.assert_allclose(u, u_ref.numpy(), rtol=1e-12, atol=1e-12 * 5.0)
        assert np.array_equal(np.asarray(ood, bool), ood_ref.numpy()), key
        assert loaded.meta["compensation"]["tables"] == spec.compensation.to_dict()["tables"]
        assert loaded.meta["compensation"]["terms"] == spec.compensation.to_dict()["terms"]
        assert (
            loaded.meta["compensation"]["not_compensable"][0]["effect"] == "sensor_periodic_error"
        )
    assert result.manifest["spec"]["has_compensation"]
    assert load_spec(result["spec"]).compensation.to_dict() == spec.compensation.to_dict()
    header = Path(result["c_header"]).read_text()
    assert "int napas_ff_compensation(const double ref[24], double out[6]);" in header
    assert "#define NAPAS_FF_HAS_COMPENSATION 1" in header


def test_parity_check_catches_a_wrong_compensation(exported):
    spec, result = exported
    terms = list(spec.compensation.terms)
    terms[0] = dataclasses.replace(terms[0], coefficient=terms[0].coefficient * (1 + 1e-6))
    other = dataclasses.replace(spec, compensation=make_comp(terms=terms))
    with pytest.raises(NapasError, match="compensation normwise relative error"):
        verify_artifact(other, result["torchscript"], n_check=500)
    gp_only = dataclasses.replace(spec, compensation=None)
    with pytest.raises(NapasError, match="has a compensation the spec lacks"):
        verify_artifact(gp_only, result["torch_export"], n_check=500)


def test_gp_only_artifacts_load_as_before(tmp_path):
    spec = make_spec("rbf", m=12)
    result = export_all(spec, tmp_path, formats=["torchscript", "torch_export"], n_check=500)
    for key in ("spec", "torchscript", "torch_export"):
        loaded = load_predictor(result[key])
        assert not loaded.has_compensation and "has_compensation" not in loaded.meta
        with pytest.raises(NapasError, match="exported without a compensation"):
            loaded.compensation_checked(np.zeros((1, 24)))
    assert "compensation" not in torch.load(result["spec"], weights_only=True)


@needs_cc
def test_c_compensation_without_terms_gives_zero(tmp_path):
    spec = dataclasses.replace(make_spec("rbf", m=9), compensation=make_comp(terms=[]))
    result = export_all(spec, tmp_path, formats=["c"], n_check=200)
    u, ood = load_predictor(result["c_library"]).compensation_checked(np.full((3, 24), 7.0))
    assert np.all(u == 0.0) and not ood.any()  # no term uses a signal: never out of domain
