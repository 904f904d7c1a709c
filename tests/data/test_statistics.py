"""Tests of napas_gpt.data.statistics: repeatability, the training-domain box, the bound."""

from __future__ import annotations

import numpy as np
import pytest

from napas_gpt.data.dataset import GridDataset
from napas_gpt.data.statistics import (
    noise_std_from_repetitions,
    output_bound,
    repeat_deviation,
    training_domain,
)
from napas_gpt.errors import NapasError

SCALE = np.array([0.026, 0.026, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
MEAN = np.array([0.012, -0.021, 1e-4, -2e-4, 1.5e-3, 1e-5, -1e-5, 2e-5])


def test_training_domain_widens_the_box_by_lengthscales():
    rng = np.random.default_rng(0)
    w = MEAN + SCALE * rng.standard_normal((200, 8))
    lengthscale = 2.0 * SCALE
    low, high = training_domain(w, lengthscale, 0.25)
    np.testing.assert_allclose(low, w.min(0) - 0.5 * SCALE, rtol=0, atol=1e-15)
    np.testing.assert_allclose(high, w.max(0) + 0.5 * SCALE, rtol=0, atol=1e-15)
    bare = training_domain(w, None)
    np.testing.assert_array_equal(bare[0], w.min(0))
    with pytest.raises(NapasError, match="domain margin"):
        training_domain(w, lengthscale, -1.0)
    with pytest.raises(NapasError, match="8 finite values"):
        training_domain(w, lengthscale[:3], 0.25)


def test_repeat_deviation_and_noise_estimate(small_dataset):
    mad = repeat_deviation(small_dataset, 0, 1)
    assert 0 < mad < 5.0
    noise = noise_std_from_repetitions(small_dataset)
    # MAD of the difference of two N(0, s^2) is 2 s / sqrt(pi): the estimate inverts that
    assert noise == pytest.approx(
        np.mean([repeat_deviation(small_dataset, a, a + 1) for a in (0, 1)]) * np.sqrt(np.pi) / 2
    )
    one = small_dataset.subset(small_dataset.experiment == 0)
    assert np.isnan(noise_std_from_repetitions(one))
    a = small_dataset.subset(small_dataset.experiment == 0)
    b = small_dataset.subset(small_dataset.experiment == 1)
    w_b = b.w.copy()
    w_b[:, 0] += 0.5  # no grid point in common any more
    shifted = GridDataset(
        w=np.vstack([a.w, w_b]),
        fz=np.concatenate([a.fz, b.fz]),
        fz_ff=np.concatenate([a.fz_ff, b.fz_ff]),
        experiment=np.concatenate([a.experiment, b.experiment]),
    )
    with pytest.raises(NapasError, match="share no grid points"):
        repeat_deviation(shifted, 0, 1)


def test_output_bound():
    assert output_bound(np.array([1.0, -3.0, 2.0])) == 15.0
    assert output_bound(np.array([1.0, -3.0]), 2.0) == 6.0
    assert output_bound(np.zeros(4)) == 1.0  # all-zero targets: any positive bound
    with pytest.raises(NapasError, match="clamp_factor must be > 0"):
        output_bound(np.ones(3), 0.0)
