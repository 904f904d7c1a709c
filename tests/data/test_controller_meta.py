"""meta.controller: design settings and explicit coefficients (sos, tf, ss) of any LTI controller."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal

from napas_gpt.constants import AXIS_NAMES, NAPAS_MASSES
from napas_gpt.data.controller_meta import ControllerMeta
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import controller_meta, design_controller
from napas_gpt.sim.lti_controller import LTIAxisController, LTIStageController

FS = 5000.0


MASSES_Z = (NAPAS_MASSES[2],) * 6  # one controller on six axes of the z mass


def _notched_sos(fs: float = FS, axis: int = 2) -> np.ndarray:
    """An axis' design at ``fs`` with a 2 kHz notch: three sections."""
    design = design_controller(fs=fs).axes[axis]
    notch = np.hstack(scipy.signal.iirnotch(2000.0, 5.0, fs))
    return np.vstack([scipy.signal.tf2sos(design.num, design.den), notch])


def _round_trip(meta: ControllerMeta) -> ControllerMeta:
    return ControllerMeta.from_dict(json.loads(json.dumps(meta.to_dict())), "<log>")


def test_design_settings_meta_is_unchanged():
    meta = controller_meta(design_controller())
    data = meta.to_dict()
    assert meta.coefficient_form is None and set(data) == {
        "bandwidth_hz",
        "fs",
        "masses",
        "integrator_ratio",
        "lead_ratio",
        "lowpass_ratio",
        "lowpass_damping",
        "type",
    }
    assert _round_trip(meta) == meta


def test_each_form_round_trips_and_gives_the_same_frequency_response():
    sos = _notched_sos()
    axis = LTIAxisController.from_sos(sos, FS, NAPAS_MASSES[2])
    num, den = scipy.signal.sos2tf(sos)
    a, b, c, d = axis.state_space()
    forms = {
        "sos": sos.tolist(),  # one entry: the same on all six axes
        "tf": [{"num": num.tolist(), "den": den.tolist()}] * 6,  # one per axis
        "ss": {"A": a.tolist(), "B": b.tolist(), "C": c.tolist(), "D": float(d[0, 0])},
    }
    f = np.logspace(0, np.log10(0.499 * FS), 400)
    reference = axis.frequency_response(f)
    for form, value in forms.items():
        meta = ControllerMeta.from_dict({"fs": FS, form: value}, "<log>")
        assert meta.coefficient_form == form and meta.bandwidth_hz is None
        again = _round_trip(meta)
        assert again == meta  # JSON text in, the same meta out
        assert ControllerMeta.from_dict(json.dumps(meta.to_dict()), "<log>") == meta
        stage = LTIStageController.from_meta(again, MASSES_Z, "<log>")
        for name, lti in zip(AXIS_NAMES, stage.axes):
            assert lti.form == form, name
            response = lti.frequency_response(f)
            # tf: polynomials lose ~1e-8 near z = 1 at 5 kHz; sos / ss keep ~1e-11
            tol = 1e-7 if form == "tf" else 1e-9
            assert np.allclose(response, reference, rtol=tol, atol=0.0), (form, name)
        # the stage writes its coefficients back in the same form
        written = stage.controller_meta()
        assert written.coefficient_form == form
        assert written.bandwidth_hz is not None and all(b > 0 for b in written.bandwidth_hz)
        assert _round_trip(written) == written


def test_a_stage_of_mixed_forms_writes_ss():
    design = design_controller(fs=FS)
    axes = list(design.axes)
    axes[2] = LTIAxisController.from_sos(_notched_sos(), FS, NAPAS_MASSES[2])
    stage = LTIStageController.of(axes, NAPAS_MASSES)
    assert {a.order for a in stage.axes} == {6}  # padded to one order
    assert [a.padding for a in stage.axes] == [2, 2, 0, 2, 2, 2]
    meta = stage.controller_meta()
    assert meta.coefficient_form == "ss"
    back = LTIStageController.from_meta(_round_trip(meta), NAPAS_MASSES, "<log>")
    f = np.logspace(0, np.log10(0.499 * FS), 200)
    for a, b in zip(stage.axes, back.axes):
        # (the design axes: tf polynomials vs their state space, ~1e-8 near z = 1)
        assert np.allclose(a.frequency_response(f), b.frequency_response(f), rtol=1e-7)
        assert b.padding == a.padding  # written unpadded, padded again


_SOS = [[1.0, 0.5, 0.1, 1.0, -0.2, 0.05]]


@pytest.mark.parametrize(
    "data, match",
    [
        ({"fs": FS, "sos": [[1.0, float("nan"), 0.0, 1.0, 0.0, 0.0]]}, r"sos \(axis x\) row 0"),
        ({"fs": FS, "sos": [[1.0, 0.5, 0.1, 1.0, -0.2]]}, r"sos \(axis x\) row 0 .*6 values"),
        ({"fs": FS, "sos": [[1.0, 0.5, 0.1, 0.0, -0.2, 0.0]]}, "a0 must be nonzero"),
        ({"fs": FS, "sos": [_SOS] * 5}, r"sos must be one entry or 6"),
        ({"fs": FS, "sos": [_SOS] * 7}, r"sos must be one entry or 6"),
        ({"fs": FS, "sos": [_SOS] * 4 + [[[1, 2, 3, 1, 0, 0]], "x"]}, r"sos \(axis rz\)"),
        ({"fs": FS, "tf": {"num": [1.0]}}, r"tf \(axis x\) must be \{'num'"),
        ({"fs": FS, "tf": {"num": [1.0], "den": [0.0, 1.0]}}, r"den\[0\] must be nonzero"),
        ({"fs": FS, "tf": {"num": [1.0], "den": []}}, "must be non-empty"),
        ({"fs": FS, "tf": {"num": ["a"], "den": [1.0]}}, r"tf \(axis x\) num must hold numbers"),
        (
            {"fs": FS, "ss": {"A": [[0.5, 0.0], [0.0, 0.2]], "B": [[1.0]], "C": [[1, 1]], "D": 0}},
            r"ss \(axis x\) B must have 2 row",
        ),
        (
            {"fs": FS, "ss": {"A": [[0.5, 0.1]], "B": [[1.0]], "C": [[1.0]], "D": 0}},
            r"ss \(axis x\) A row 0 must have 1 values",
        ),
        ({"fs": FS, "ss": {"A": [[0.5]], "B": [[1.0]], "C": [[1.0]]}}, "exactly the keys A, B"),
        ({"fs": FS, "ss": {"A": [[0.5]], "B": [[1]], "C": [[1]], "D": float("inf")}}, "finite"),
        ({"fs": FS, "sos": _SOS, "tf": {"num": [1], "den": [1]}}, r"2 forms \['sos', 'tf'\]"),
        ({"sos": _SOS}, r"missing \['fs'\]"),
        ({"fs": FS}, r"missing \['bandwidth_hz'\] \(or the coefficients: sos, tf or ss\)"),
    ],
)
def test_bad_coefficients_are_a_one_line_error_naming_key_and_axis(data, match):
    with pytest.raises(NapasError, match=match) as err:
        ControllerMeta.from_dict(data, "<log.npz>")
    assert "\n" not in str(err.value) and "<log.npz>" in str(err.value)


def test_unstable_coefficients_are_refused_with_the_axis():
    stable = [_notched_sos(axis=i).tolist() for i in range(6)]
    unstable = [[1.0, 0.0, 0.0, 1.0, -1.2, 0.0]]  # a pole at z = 1.2
    meta = ControllerMeta.from_dict({"fs": FS, "sos": [stable[0], unstable, *stable[2:]]}, "<a>")
    with pytest.raises(
        NapasError,
        match=r"<a>: meta.controller \(sos\): the controller of axis y "
        r"is unstable \(pole \|z\| = 1.2 > 1\)",
    ):
        LTIStageController.from_meta(meta, NAPAS_MASSES, "<a>")
    flipped = np.asarray(stable[0])
    flipped[0, :3] *= -1.0  # positive feedback on x
    meta = ControllerMeta.from_dict({"fs": FS, "sos": [flipped.tolist(), *stable[1:]]}, "<b>")
    with pytest.raises(
        NapasError,
        match=r"axis x gives an unstable closed loop with the "
        r"nominal mass 9.4 \(max \|pole\| 1\.\d+",
    ):
        LTIStageController.from_meta(meta, NAPAS_MASSES, "<b>")
