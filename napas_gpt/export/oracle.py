"""The parity oracle: a :class:`~napas_gpt.export.spec.PredictorSpec` evaluated literally.

Slow, float64 numpy, straight from the formula of :mod:`napas_gpt.export.spec` (no
expansion, no folding): every exported format must match it (``tests/export``, and the
check :func:`napas_gpt.export.pipeline.export_all` runs on every artifact it writes).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from napas_gpt.errors import NapasError
from napas_gpt.export.spec import LINEAR_DIMS, PredictorSpec, as_array, input_rows

__all__ = ["reference_kernel", "reference_out_of_domain", "reference_predict", "reference_std"]


def reference_kernel(spec: PredictorSpec, w: Any) -> np.ndarray:
    """Kernel matrix ``k(z(w_b), Z_m)`` (B, M), literally from the formula (float64)."""
    wn = input_rows(as_array(w, "w"), "predictor")
    s = spec.input_scale
    z = (wn - spec.input_mean) / s
    zi = spec.inducing
    out = np.empty((z.shape[0], zi.shape[0]))
    for start in range(0, z.shape[0], 256):
        zb = z[start : start + 256]
        d = zb[:, None, :] - zi[None, :, :]  # (b, M, 8)
        expo = -0.5 * np.sum((d / spec.rbf_lengthscale) ** 2, axis=-1)
        if spec.has_periodic:
            assert spec.period is not None and spec.periodic_lengthscale is not None
            sin2 = np.sin(np.pi * d * s / spec.period) ** 2
            expo = expo - np.sum(sin2, axis=-1) / (2.0 * spec.periodic_lengthscale**2)
        k = spec.outputscale * np.exp(expo)
        if spec.has_linear:
            assert spec.linear_variance is not None and spec.linear_offset is not None
            for i, v in enumerate(LINEAR_DIMS):
                c = spec.linear_offset[i]
                k = k + spec.linear_variance[i] * np.outer(zb[:, v] - c, zi[:, v] - c)
        out[start : start + 256] = k
    return out


def reference_predict(spec: PredictorSpec, w: Any, *, apply_clamp: bool = False) -> np.ndarray:
    """Slow, literal float64 posterior mean ``output_mean + k(z(w), Z) @ weights`` (B,).

    With ``apply_clamp`` the result is clipped to ``[-clamp, clamp]`` as the exported
    predictors do (non-finite inputs are not special-cased here).
    """
    y = spec.output_mean + reference_kernel(spec, w) @ spec.weights
    if apply_clamp:
        y = np.clip(y, -spec.clamp, spec.clamp)
    return y


def reference_std(spec: PredictorSpec, w: Any) -> np.ndarray:
    """Latent predictive std ``sqrt(max(k_*^T V k_*, 0))`` (B,); needs ``variance_matrix``."""
    if spec.variance_matrix is None:
        raise NapasError("predictor spec has no variance_matrix: predictive std is unavailable")
    k = reference_kernel(spec, w)
    var = np.einsum("bm,mn,bn->b", k, spec.variance_matrix, k)
    return np.sqrt(np.maximum(var, 0.0))


def reference_out_of_domain(spec: PredictorSpec, w: Any) -> np.ndarray:
    """Boolean (B,): outside the domain box, non-finite, or std above ``std_threshold``."""
    wn = input_rows(as_array(w, "w"), "predictor")
    with np.errstate(invalid="ignore"):
        ood = (wn < spec.domain_low).any(1) | (wn > spec.domain_high).any(1)
    ood |= ~np.isfinite(wn).all(1)
    if spec.variance_matrix is not None:
        assert spec.std_threshold is not None
        finite = ~ood
        std = np.zeros(wn.shape[0])
        if finite.any():
            std[finite] = reference_std(spec, wn[finite])
        ood |= std > spec.std_threshold
    return ood
