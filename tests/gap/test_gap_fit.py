"""Fits: the significance statistic's noise variance, Gram-based least squares, errors."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import FS, equivalent_force_noise, noise_part
from scipy.signal import lfilter

from napas_gpt.gap.fit import Block, LinearFit, noise_product_var, predict_blocks
from napas_gpt.gap.noise import estimate_noise


def test_noise_product_variance_matches_monte_carlo():
    noise = estimate_noise(
        equivalent_force_noise(20000, 0.01, 5e-9, 3), [(2, 20000)], FS, (20.0, 0.45), 50.0, 512
    )
    n = 4000
    part = noise_part(np.zeros((n, 6)), noise)
    rng = np.random.default_rng(4)
    p = np.zeros((part.n, 6))
    p[:, 2] = np.sin(np.arange(part.n) / 40.0) + 0.3 * rng.standard_normal(part.n)
    predicted = noise_product_var(p, part)
    draws = []
    for seed in range(150):
        q = noise_part(equivalent_force_noise(n, 0.01, 5e-9, 100 + seed), noise)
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


def test_gram_products_of_a_new_block_are_its_own_not_a_freed_blocks():
    """The part's cached Gram products belong to one block each. Blocks built, fitted and
    freed in a loop (a search's trials) must each get their own products: keyed by
    ``id()``, a new block at a freed one's address read the old one's sums."""
    rng = np.random.default_rng(9)
    n = 300
    y = np.zeros((n, 6))
    y[:, 2] = rng.standard_normal(n)
    part = _stub_part(y)
    serials = set()
    for trial in range(200):
        column = rng.standard_normal((n, 1))
        block = Block({2: column}, {}, 1)
        serials.add(block.serial)
        theta, _ = LinearFit(part).solve([block])
        expected = float(column[:, 0] @ y[:, 2]) / float(column[:, 0] @ column[:, 0])
        assert theta[0] == pytest.approx(expected, rel=1e-9), trial
        del block, column
    assert len(serials) == 200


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
