"""napas_gpt.data.spatial: force maps and their spatial spectrum (the FFT pitch estimate)."""

import numpy as np

from napas_gpt.data.dataset import GridDataset
from napas_gpt.data.spatial import estimate_pitch, force_map, spatial_spectrum


def test_fft_recovers_twin_pitch_within_5pct(twin, small_dataset):
    true = twin.effects["magnet_pitch_ripple"].pitch
    assert abs(estimate_pitch(small_dataset) - true) / true < 0.05


def test_fft_recovers_pure_sinusoid_period():
    x = np.arange(0.01, 0.1001, 0.002)
    X, Y = np.meshgrid(x, x)
    fz = 92.0 - 3.0 * np.cos(2 * np.pi * X / 0.029)
    w = np.column_stack([X.ravel(), Y.ravel(), np.zeros((X.size, 6))])
    ds = GridDataset(w, fz.ravel(), np.full(X.size, 92.0), np.zeros(X.size, int))
    spec = spatial_spectrum(force_map(ds, 0))
    assert abs(spec.dominant_period - 0.029) / 0.029 < 0.02


def test_a_map_too_small_for_a_spectrum_is_one_line():
    """3 x 3 points: a Hann window of zero sum made NaN amplitudes with a numpy warning."""
    import pytest

    from napas_gpt.errors import NapasError

    x = np.array([0.01, 0.02, 0.03])
    X, Y = np.meshgrid(x, x)
    w = np.column_stack([X.ravel(), Y.ravel(), np.zeros((X.size, 6))])
    fz = 92.0 + 0.1 * X.ravel() + Y.ravel() ** 2
    ds = GridDataset(w, fz, np.full(X.size, 92.0), np.zeros(X.size, int))
    with pytest.raises(NapasError, match=r"force map of 3 x 3 grid points is too small"):
        spatial_spectrum(force_map(ds, 0))
