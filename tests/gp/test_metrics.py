"""napas_gpt.gp.metrics: the Best Fit Ratio of the paper's eq. 10 and its noise ceiling."""

from __future__ import annotations

import numpy as np
import pytest

from napas_gpt.errors import NapasError
from napas_gpt.gp.metrics import best_fit_ratio, bfr_ceiling


def test_bfr_is_paper_eq10():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert best_fit_ratio(y, y) == 100.0
    assert best_fit_ratio(y, np.full(4, y.mean())) == 0.0
    yh = y + np.array([0.1, -0.1, 0.1, -0.1])
    expect = 100 * (1 - np.linalg.norm(y - yh) / np.linalg.norm(y - y.mean()))
    assert best_fit_ratio(y, yh) == pytest.approx(expect)
    assert best_fit_ratio(y, -10 * y) == 0.0  # clipped at 0
    with pytest.raises(NapasError, match="constant"):
        best_fit_ratio(np.ones(3), np.ones(3))
    assert bfr_ceiling(np.array([-1.0, 1.0]), 0.1) == pytest.approx(90.0)


def test_bfr_refuses_mismatched_and_empty_inputs():
    with pytest.raises(NapasError, match="3 values but the prediction has 2"):
        best_fit_ratio(np.ones(3), np.ones(2))
    with pytest.raises(NapasError, match="empty"):
        best_fit_ratio(np.zeros(0), np.zeros(0))


def test_the_noise_free_signal_reaches_the_ceiling_in_expectation():
    # y = s + e with white e of std 0.3: predicting s gives BFR -> 100 (1 - 0.3 / std y).
    rng = np.random.default_rng(0)
    s = np.sin(np.linspace(0.0, 60.0, 200_000))
    y = s + rng.normal(0.0, 0.3, s.size)
    assert best_fit_ratio(y, s) == pytest.approx(bfr_ceiling(y, 0.3), abs=0.1)
