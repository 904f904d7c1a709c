"""Tests of napas_gpt.data.statistics: repeatability, the training-domain box, the bound."""

from __future__ import annotations

import numpy as np
import pytest

from napas_gpt.data.statistics import (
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
