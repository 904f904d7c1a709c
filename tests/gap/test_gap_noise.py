"""Noise floor: the two-part PSD model and the whitened noise energy it predicts."""

from __future__ import annotations

import numpy as np
from gap_helpers import FS, MASSES, equivalent_force_noise, noise_part

from napas_gpt.gap.fit import part_stats
from napas_gpt.gap.noise import estimate_noise


def test_noise_model_recovers_white_and_sensor_parts():
    sigma_w, sigma_n = 0.02, 5e-9
    x = equivalent_force_noise(40000, sigma_w, sigma_n, 0)
    model = estimate_noise(x, [(2, 40000)], FS, (20.0, 0.45), 50.0, 1024)
    alpha = 2 * sigma_w**2 / FS
    beta = MASSES**2 * sigma_n**2 * (2 / FS) * FS**4
    assert np.allclose(model.white, alpha, rtol=0.1)
    assert np.allclose(model.sensor, beta, rtol=0.05)
    assert np.all(model.misfit < 0.1)


def test_whitened_noise_energy_matches_the_model():
    x = equivalent_force_noise(30000, 0.01, 5e-9, 1)
    noise = estimate_noise(x, [(2, 30000)], FS, (20.0, 0.45), 50.0, 1024)
    fresh = equivalent_force_noise(30000, 0.01, 5e-9, 2)  # another realisation, same noise
    part = noise_part(fresh, noise)
    stats = part_stats(part.y, part)
    # excess within a few noise-energy standard deviations of zero on every axis
    assert np.all(np.abs(stats.excess()) < 4 * stats.noise_std + 0.01 * stats.noise)
    assert part.whitener.burn_in > 0 and part.n == 30000 - 2 - part.whitener.burn_in
