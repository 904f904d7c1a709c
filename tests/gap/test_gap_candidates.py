"""Candidate library: bases, the delay operator, configuration (built-ins and a user's own)."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.signals import fractional_delay
from napas_gpt.errors import NapasError
from napas_gpt.gap.candidates import (
    BUILTIN,
    ActuatorDelay,
    Candidate,
    build_candidates,
    default_candidates,
)
from napas_gpt.gap.config import GapConfig
from napas_gpt.gap.signals import signals_from_log

LIBRARY = (
    "magnet_pitch_ripple",
    "frame_coupling",
    "tilt_trend",
    "eddy_damping",
    "force_crosstalk",
    "actuator_delay",
    "gain_error",
    "sensor_periodic_error",
)


@pytest.fixture(scope="module")
def signals(controller):
    log = synthetic_log(controller, noise=5e-9)
    log.q_cm[:] = 1e-6 * np.sin(np.arange(len(log))[:, None] / 500.0 + np.arange(6))
    return signals_from_log(log, NAPAS_MASSES)


def test_library_names_kinds_and_entry_points():
    assert tuple(BUILTIN) == LIBRARY
    kinds = {c.name: (c.kind, c.enters, c.exogenous) for c in default_candidates()}
    assert kinds["sensor_periodic_error"] == ("sensor", "measurement", True)
    assert all(kinds[n] == ("static", "force", True) for n in LIBRARY[:3])
    assert all(kinds[n] == ("dynamic", "force", False) for n in LIBRARY[3:7])
    assert [c.name for c in build_candidates(GapConfig().candidates)] == list(LIBRARY)


@pytest.mark.parametrize("name", LIBRARY)
def test_basis_shapes_and_names(name, signals):
    cand = BUILTIN[name]()
    nl = {k: 0.5 * (lo + hi) for k, (lo, hi) in cand.nonlinear_bounds().items()}
    basis = cand.basis(signals, nl)
    n = len(signals)
    assert basis.columns.shape[:2] == (n, 6) and len(basis.names) == basis.columns.shape[2]
    assert np.all(np.isfinite(basis.columns))
    theta = np.random.default_rng(1).standard_normal(basis.columns.shape[2]) * 1e-3
    assert set(cand.parameters(theta, nl)) >= set(basis.names)


def test_delay_is_a_fixed_offset_with_linear_interpolation(signals):
    basis = ActuatorDelay().basis(signals, {"delay": 1.25 / signals.fs})
    f = signals.f_cmd
    k = 100
    delayed = 0.75 * f[k - 1] + 0.25 * f[k - 2]
    assert basis.columns.shape[2] == 0
    assert np.allclose(basis.offset[k], delayed - f[k])
    # ... which is the shared delay operator, the first sample held before the start
    assert np.allclose(basis.offset, fractional_delay(f, 1.25) - f, atol=0.0)


def test_user_candidate_through_config(tmp_path, monkeypatch, signals):
    (tmp_path / "my_lab_gap.py").write_text(
        textwrap.dedent(
            """
            import numpy as np
            from napas_gpt.gap.candidates import Candidate
            from napas_gpt.gap.terms import Basis

            class CableSlab(Candidate):
                name = "cable_slab"
                kind = "dynamic"

                def __init__(self, *, axis_index=0, **kw):
                    super().__init__(**kw)
                    self.axis_index = axis_index

                def basis(self, signals, nonlinear):
                    cols = np.zeros((len(signals), 6, 1))
                    cols[:, self.axis_index, 0] = signals.ref[:, self.axis_index] - 0.05
                    return Basis(cols, ["stiffness"])
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("my_lab_gap", None)
    cands = build_candidates(
        {
            "gain_error": {"_target_": "napas_gpt.gap.candidates.GainError", "axes": ["z", "rx"]},
            "my_slab": {"_target_": "my_lab_gap.CableSlab", "axis_index": 1},
            "tilt_trend": {"enabled": False},
        }
    )
    assert [c.name for c in cands] == ["gain_error", "my_slab"]
    assert cands[1].basis(signals, {}).columns[:, 1, 0].std() > 0
    assert cands[1].exogenous  # a user's basis of the log is injected open loop


@pytest.mark.parametrize(
    "cfg, match",
    [
        ({"nope": {}}, "no _target_ and not a built-in"),
        (
            {"x": {"_target_": "napas_gpt.errors.NapasError"}},
            "not a napas_gpt.gap.candidates.Candidate",
        ),
        ({"x": {"_target_": "no.such.module.Cls"}}, "cannot build"),
        ({"gain_error": {"axes": ["w"]}}, "unknown axis 'w'"),
        ({"gain_error": {"colour": 3}}, "bad parameters"),
        ({"eddy_damping": {"enabled": False}}, "no candidate enabled"),
        ({"actuator_delay": {"delay_range": [0.01, 0.0]}}, "low < high"),
    ],
)
def test_bad_candidate_config(cfg, match):
    with pytest.raises(NapasError, match=match):
        build_candidates(cfg)


def test_candidate_base_is_abstract(signals):
    with pytest.raises(NotImplementedError):
        Candidate().basis(signals, {})
