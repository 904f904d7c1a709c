"""Noise floor, whitening, the significance statistic and the Gram-based fits."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.gap.attribution import (
    Block,
    LinearFit,
    PartData,
    _noise_product_var,
    estimate_noise,
    part_stats,
    predict_blocks,
)
from napas_gpt.gap.candidates import signals_from_log
from napas_gpt.gap.replay import mass_second_difference, zoh_average

FS = 2000.0
MASSES = np.asarray(NAPAS_MASSES)


def _noise(n, sigma_w, sigma_n, seed):
    rng = np.random.default_rng(seed)
    w = sigma_w * rng.standard_normal((n, 6))
    s = sigma_n * rng.standard_normal((n, 6))
    x = zoh_average(w) + mass_second_difference(s, MASSES, 1 / FS)
    x[:2] = 0.0
    return x


def test_noise_model_recovers_white_and_sensor_parts():
    sigma_w, sigma_n = 0.02, 5e-9
    x = _noise(40000, sigma_w, sigma_n, 0)
    model = estimate_noise(x, [(2, 40000)], FS, (20.0, 0.45), 50.0, 1024)
    alpha = 2 * sigma_w**2 / FS
    beta = MASSES**2 * sigma_n**2 * (2 / FS) * FS**4
    assert np.allclose(model.white, alpha, rtol=0.1)
    assert np.allclose(model.sensor, beta, rtol=0.05)
    assert np.all(model.misfit < 0.1)


def _part(x, noise, seed=0):
    log = synthetic_log_stub(len(x))
    part = PartData("p", log, x, [(2, len(x))])
    part.prepare(noise)
    return part


def synthetic_log_stub(n):
    from napas_gpt.data.log import ClosedLoopLog

    z = np.zeros((n, 6))
    log = ClosedLoopLog(
        t=np.arange(n) / FS, ref=z, q=z, q_cm=z, f_fb=z, f_ff=z, meta={"sample_rate": FS}
    )
    return signals_from_log(log, NAPAS_MASSES)


def test_whitened_noise_energy_matches_the_model():
    x = _noise(30000, 0.01, 5e-9, 1)
    noise = estimate_noise(x, [(2, 30000)], FS, (20.0, 0.45), 50.0, 1024)
    fresh = _noise(30000, 0.01, 5e-9, 2)  # another realisation, same noise
    part = _part(fresh, noise)
    stats = part_stats(part.y, part)
    # excess within a few noise-energy standard deviations of zero on every axis
    assert np.all(np.abs(stats.excess()) < 4 * stats.noise_std + 0.01 * stats.noise)
    assert part.whitener.burn_in > 0 and part.n == 30000 - 2 - part.whitener.burn_in


def test_noise_product_variance_matches_monte_carlo():
    noise = estimate_noise(_noise(20000, 0.01, 5e-9, 3), [(2, 20000)], FS, (20.0, 0.45), 50.0, 512)
    n = 4000
    part = _part(np.zeros((n, 6)), noise)
    rng = np.random.default_rng(4)
    p = np.zeros((part.n, 6))
    p[:, 2] = np.sin(np.arange(part.n) / 40.0) + 0.3 * rng.standard_normal(part.n)
    predicted = _noise_product_var(p, part)
    draws = []
    for seed in range(150):
        q = _part(_noise(n, 0.01, 5e-9, 100 + seed), noise)
        draws.append(float(np.sum(p * q.y)))
    assert np.var(draws) == pytest.approx(predicted, rel=0.3)


def test_gram_fit_equals_stacked_least_squares():
    rng = np.random.default_rng(5)
    n = 500
    y = rng.standard_normal((n, 6))
    b1 = Block({2: rng.standard_normal((n, 3)), 0: rng.standard_normal((n, 3))}, {}, 3)
    b2 = Block(
        {2: rng.standard_normal((n, 2))}, {1: rng.standard_normal(n), 2: rng.standard_normal(n)}, 2
    )

    class _P:
        pass

    part = _P()
    part.y, part._gram = y, {}
    theta, ssr = LinearFit(part).solve([b1, b2])
    # reference: stack axes as rows
    cols = np.zeros((n * 6, 5))
    off = np.zeros(n * 6)
    for a, m in b1.free.items():
        cols[a::6, :3] = m
    for a, m in b2.free.items():
        cols[a::6, 3:] = m
    for a, v in b2.offset.items():
        off[a::6] = v
    ref, *_ = np.linalg.lstsq(cols, y.reshape(-1) - off, rcond=None)
    assert np.allclose(theta, ref, atol=1e-10)
    pred = predict_blocks([b1, b2], theta, n)
    assert ssr == pytest.approx(float(np.sum((y - pred) ** 2)), rel=1e-9)
    assert LinearFit(part).evaluate([b1, b2], theta) == pytest.approx(ssr, rel=1e-9)


def _stub_part(y):
    class _P:
        pass

    part = _P()
    part.y, part._gram, part.n = y, {}, y.shape[0]
    return part


def test_standard_errors_cover_white_and_correlated_residuals():
    """Reported errors match the Monte-Carlo spread, also for a slow, correlated residual."""
    rng = np.random.default_rng(3)
    n, trials = 8000, 150
    # A slow regressor on z (on while "moving", off at standstill), like the eddy lift.
    column = (np.arange(n) // 1000 % 2).astype(float)[:, None]
    block = Block({2: column}, {}, 1)
    for kind in ("white", "correlated"):
        estimates, reported = [], []
        for _ in range(trials):
            e = rng.standard_normal(n)
            if kind == "correlated":  # AR(1), ~1 s memory at 2 kHz: a structured misfit
                e = lfilter([1.0], [1.0, -0.999], e) * np.sqrt(1 - 0.999**2)
            y = np.zeros((n, 6))
            y[:, 2] = 0.5 * column[:, 0] + e
            fit = LinearFit(_stub_part(y))
            theta, _ = fit.solve([block])
            estimates.append(theta[0])
            reported.append(fit.standard_errors([block], theta, cluster_samples=1000)[0])
        spread = float(np.std(estimates))
        typical = float(np.median(reported))
        assert 0.6 * spread < typical < 2.0 * spread, (kind, spread, typical)
