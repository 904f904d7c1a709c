"""The discrepancy GP: which motion signal the remaining equivalent force depends on."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError
from napas_gpt.gap.discrepancy import FEATURE_UNITS, fit_discrepancy, motion_features
from napas_gpt.gap.signals import signals_from_log

FS = 2000.0
N = 8000  # 4 s at 2 kHz
NAMES = ["x", "y", "vx", "u1", "u2", "u3", "u4", "t"]
# Small sizes keep each fit well under a second; the defaults are for real logs.
SMALL = {"max_points": 600, "fit_points": 300, "iterations": 60}


def _features(rng: np.random.Generator) -> np.ndarray:
    """8 motion-like features: x back and forth along a path (so x and t are correlated,
    as on a real log), a smooth y, vx = dx/dt, four white ones and t [s]."""
    t = np.arange(N) / FS
    u = rng.standard_normal((N, len(NAMES)))
    u[:, 0] = 0.05 + 0.03 * np.sin(2 * np.pi * t / 1.7) + 2e-4 * rng.standard_normal(N)
    u[:, 1] = 0.04 + 0.01 * np.sin(2 * np.pi * 0.3 * t)
    u[:, 2] = np.gradient(u[:, 0], 1 / FS)
    u[:, -1] = t
    return u


def _split(u: np.ndarray, r: np.ndarray):
    """Interleaved 0.5 s blocks, every third one for the test part (test times lie
    between training times, as on a log split into blocks)."""
    test = (np.arange(len(r)) // 1000) % 3 == 2
    return u[~test], r[~test], u[test], r[test]


def _fit(residual_of, seed: int = 0, **kw):
    rng = np.random.default_rng(seed)
    u = _features(rng)
    r = residual_of(u) + 0.01 * rng.standard_normal(N)
    return fit_discrepancy(*_split(u, r), NAMES, axis="z", **(SMALL | kw))


def test_x_dependent_residual_points_at_x():
    fit = _fit(lambda u: 0.05 * np.sin(2 * np.pi * u[:, 0] / 0.03))
    assert fit.ranked[0][0] == "x"
    assert fit.relevance["x"] > 0.5
    assert fit.explained_pct > 60.0
    assert math.isclose(sum(fit.relevance.values()), 1.0)
    # The fitted noise is the added 0.01 (white) to within a factor of two.
    assert 0.005 < fit.noise_std < 0.02
    assert (fit.n_train, fit.n_fit, fit.n_test) == (600, 300, 2000)
    json.dumps(fit.to_dict())


def test_time_dependent_residual_points_at_t():
    fit = _fit(lambda u: 0.05 * np.sin(2 * np.pi * u[:, -1] / 3.0))
    # y (a function of t here) takes some relevance too: ARD shares it over correlated
    # features; t stays first.
    assert fit.ranked[0][0] == "t"
    assert fit.explained_pct > 60.0


def test_pure_noise_explains_nothing():
    fit = _fit(lambda u: np.zeros(len(u)))
    assert fit.explained_pct < 10.0
    assert 0.007 < fit.noise_std < 0.013


def test_seeded_fit_is_reproducible_and_drops_constant_features():
    rng = np.random.default_rng(3)
    u = np.column_stack([_features(rng), np.full(N, 0.1)])  # a constant ninth feature
    r = 0.05 * np.sin(2 * np.pi * u[:, 0] / 0.03) + 0.01 * rng.standard_normal(N)
    names = [*NAMES, "z"]
    kw = {"max_points": 300, "fit_points": 200, "iterations": 20}
    a = fit_discrepancy(*_split(u, r), names, axis="z", seed=7, **kw)
    b = fit_discrepancy(*_split(u, r), names, axis="z", seed=7, **kw)
    c = fit_discrepancy(*_split(u, r), names, axis="z", seed=8, **kw)
    assert a.relevance == b.relevance and a.explained_pct == b.explained_pct
    assert a.noise_std == b.noise_std
    assert a.relevance != c.relevance  # another seed, another subsample
    assert a.relevance["z"] == 0.0 and a.lengthscale["z"] == math.inf
    assert a.to_dict()["lengthscale"]["z"] is None


def test_flat_residual_fits_nothing():
    u = _features(np.random.default_rng(0))
    fit = fit_discrepancy(*_split(u, np.full(N, 0.2)), NAMES, axis="rx", **SMALL)
    assert fit.explained_pct == 0.0 and fit.n_fit == 0
    assert set(fit.relevance.values()) == {0.0}


@pytest.mark.parametrize(
    ("where", "match"),
    [("features", "training features has 1 non-finite rows"), ("test", "test residual")],
)
def test_non_finite_input_is_a_one_line_error(where, match):
    u = _features(np.random.default_rng(0))
    r = np.zeros(N)
    if where == "features":
        u[10, 3] = np.nan
    else:
        r[5000] = np.inf  # in the test part (block 5)
    with pytest.raises(NapasError, match=match) as err:
        fit_discrepancy(*_split(u, r), NAMES, axis="y", **SMALL)
    assert "\n" not in str(err.value) and "(y)" in str(err.value)


def test_too_few_rows_and_bad_names_are_errors():
    u = _features(np.random.default_rng(0))
    r = np.zeros(N)
    with pytest.raises(NapasError, match="at least 50 training"):
        fit_discrepancy(u[:40], r[:40], u, r, NAMES, axis="x")
    with pytest.raises(NapasError, match="8 feature names but 7"):
        fit_discrepancy(u[:, 1:], r, u[:, 1:], r, NAMES, axis="x")
    with pytest.raises(NapasError, match="unique"):
        fit_discrepancy(u, r, u, r, ["x"] * 8, axis="x")


def test_motion_features_of_a_log():
    n = 2000
    t = np.arange(n) / FS
    ref = np.zeros((n, 6))
    ref[:, 0] = 0.5 * 0.1 * t**2  # constant 0.1 m/s^2 along x
    f_ff = np.zeros((n, 6))
    f_ff[:, 2] = 92.0
    log = ClosedLoopLog(
        t=t, ref=ref, q=ref, q_cm=np.zeros((n, 6)), f_fb=np.zeros((n, 6)), f_ff=f_ff,
        meta={"sample_rate": FS},
    )  # fmt: skip
    sig = signals_from_log(log, NAPAS_MASSES)
    u, names = motion_features(sig)
    assert names == list(FEATURE_UNITS) and u.shape == (n, 13)
    col = {k: u[:, i] for i, k in enumerate(names)}
    np.testing.assert_allclose(col["x"], ref[:, 0])
    np.testing.assert_allclose(col["t"], t)
    np.testing.assert_allclose(col["f_z"], 92.0)
    np.testing.assert_array_equal(col["vx"], sig.velocity[:, 0])
    np.testing.assert_allclose(col["ax"], np.gradient(sig.velocity[:, 0], 1 / FS))
    mid = slice(600, 1400)  # away from the edges of the velocity low-pass
    np.testing.assert_allclose(col["vx"][mid], 0.1 * t[mid], rtol=1e-3)
    np.testing.assert_allclose(col["ax"][mid], 0.1, rtol=1e-2)
