"""Validation metrics."""

from __future__ import annotations

import numpy as np

from napas_gpt.errors import NapasError


def best_fit_ratio(y: np.ndarray, y_hat: np.ndarray) -> float:
    r"""Best Fit Ratio in percent, paper eq. 10:

    .. math:: \mathrm{BFR} = 100\,\% \cdot \max\Big(1 - \frac{\lVert y - \hat y\rVert_2}
              {\lVert y - \bar y\rVert_2},\ 0\Big)
    """
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    y_hat = np.asarray(y_hat, dtype=np.float64).reshape(-1)
    if y.shape != y_hat.shape:
        raise NapasError(f"BFR: y has {y.shape[0]} values but the prediction has {y_hat.shape[0]}")
    if y.size == 0:
        raise NapasError("BFR: empty validation set")
    denom = float(np.linalg.norm(y - y.mean()))
    if denom == 0.0:
        raise NapasError("BFR: validation target is constant")
    return 100.0 * max(1.0 - float(np.linalg.norm(y - y_hat)) / denom, 0.0)


def bfr_ceiling(y: np.ndarray, noise_std: float) -> float:
    """Upper bound on the expected BFR for targets with white noise ``noise_std``:
    100 (1 - sigma_e / sigma_y), reached by a model that predicts the noise-free signal."""
    sy = float(np.std(np.asarray(y, dtype=np.float64)))
    return 100.0 * max(1.0 - noise_std / sy, 0.0)
