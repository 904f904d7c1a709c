"""Generic terms: bases on fixed scales, the map-error columns, readable findings."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.errors import NapasError
from napas_gpt.gap.candidates import build_generic
from napas_gpt.gap.generic_candidates import (
    GENERIC,
    MassError,
    Offset,
    StaticMapError,
    TimeDrift,
)
from napas_gpt.gap.signals import signals_from_log


@pytest.fixture(scope="module")
def signals(controller):
    return signals_from_log(synthetic_log(controller), NAPAS_MASSES)


def test_every_generic_term_has_named_columns_on_its_axes(signals):
    for cls in GENERIC.values():
        cand = cls()
        basis = cand.basis(signals, {})
        assert basis.columns.shape[:2] == (len(signals), 6)
        assert len(cand.axis_of_columns()) == basis.columns.shape[2] == len(basis.names)
        for j, a in enumerate(cand.axis_of_columns()):
            others = np.delete(basis.columns[:, :, j], a, axis=1)
            assert not np.any(others), (cand.name, j)
        assert cand.kind == "generic" and cand.enters == "force"


def test_drift_uses_seconds_not_the_log_length(signals):
    basis = TimeDrift(degree=1, time_scale_s=10.0, axes="z").basis(signals, {})
    t = signals.t - signals.t[0]
    assert np.allclose(basis.columns[:, 2, 0], t / 10.0)


def test_mass_error_sign_and_finding(signals):
    # A payload dm: the sim misses the inertial force -dm a.
    cand = MassError(axes="x")
    dm = 0.28
    force = cand.basis(signals, {}).evaluate([dm])[:, 0]
    assert np.allclose(force, -dm * signals.ref_acc[:, 0])
    finding = cand.finding(0, np.array([dm]), signals, 0.01)
    assert finding["relative"] == pytest.approx(dm / NAPAS_MASSES[0])
    assert "mass error on x +3" in finding["text"]


def test_static_map_columns_follow_the_attached_map(signals):
    cand = StaticMapError(degree=2)
    assert cand.basis(signals, {}).columns.shape[2] == 5  # degree 1..2: 2 + 3 polynomials
    cand.attach(lambda w: 2.0 * np.sin(2 * np.pi * w[:, 0] / 0.027))
    basis = cand.basis(signals, {})
    assert basis.names[-3:] == ["map_scale", "map_shift_x", "map_shift_y"]
    x = signals.xy[:, 0]
    assert np.allclose(basis.columns[:, 2, -3], 2.0 * np.sin(2 * np.pi * x / 0.027))
    slope = 2.0 * 2 * np.pi / 0.027 * np.cos(2 * np.pi * x / 0.027)
    assert np.allclose(basis.columns[:, 2, -2], slope, atol=1e-3 * np.max(np.abs(slope)))
    assert np.allclose(basis.columns[:, 2, -1], 0.0)
    text = cand.finding(2, np.array([0.0] * 5 + [0.02, 1e-5, 0.0]), signals, 0.12)["text"]
    assert text.startswith("learned static map error on z, 0.12 N rms")


def test_offset_finding_and_config(signals):
    assert (
        "constant force on z, +0.5 N" in Offset().finding(2, np.array([0.5]), signals, 0.5)["text"]
    )
    assert [c.name for c in build_generic({"offset": {}, "drift": {"enabled": False}})] == [
        "offset"
    ]
    assert build_generic({}) == []
    with pytest.raises(NapasError, match="degree"):
        TimeDrift(degree=0)
    with pytest.raises(NapasError, match="gap.generic.bogus"):
        build_generic({"bogus": {}})
