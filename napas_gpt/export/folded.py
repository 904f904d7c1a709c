"""The fast form of a predictor spec, precomputed once and shared by the torch and C exporters."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from napas_gpt.export.spec import LINEAR_DIMS, N_INPUTS, PredictorSpec

__all__ = ["FoldedPredictor", "fold_constants"]


@dataclass(frozen=True)
class FoldedPredictor:
    """Precomputed constants of the fast predictor, shared by the torch and C exporters.

    With features ``g(w) = [u, cos(theta), sin(theta)]`` (F = 8, or 24 for the periodic
    kernel), ``u = (w - rbf_shift) * rbf_inv`` and ``theta = (w - input_mean) * omega``::

        a_m(w)  = b_m + g(w) . G_m - |u|^2 / 2                 (one exponent per point)
        y_raw   = output_mean + sum_m weights_m exp(a_m)
                  + sum_{v<2} (w_v - lin_shift_v) lin_coef_v      (linear kernels)
        k_m     = exp(a_m) + sum_{v<2} (w_v - lin_shift_v) lin_basis[v, m]

    This is the kernel written as ``-|u - U_m|^2 / 2`` expanded (the inducing points are
    centred first, which keeps the cancellation error of the expansion at a few ulp of
    ``|u|^2``) and ``sin^2(x) = (1 - cos 2x) / 2`` with the cosine difference expanded.
    """

    n_inducing: int
    n_features: int
    periodic: bool
    linear: bool
    rbf_shift: np.ndarray  # (8,)
    rbf_inv: np.ndarray  # (8,)
    input_mean: np.ndarray  # (8,)
    omega: float  # 2 pi / p (0 when not periodic)
    G: np.ndarray  # (M, F)
    b: np.ndarray  # (M,)
    weights: np.ndarray  # (M,)
    output_mean: float
    lin_shift: np.ndarray  # (2,)
    lin_coef: np.ndarray  # (2,)
    lin_basis: np.ndarray  # (2, M)
    domain_low: np.ndarray
    domain_high: np.ndarray
    clamp: float
    variance_matrix: np.ndarray | None  # (M, M)
    var_threshold: float  # std_threshold ** 2 (inf when no variance)


def fold_constants(spec: PredictorSpec) -> FoldedPredictor:
    """Precompute the fast form of ``spec`` (see :class:`FoldedPredictor`)."""
    spec.validate()
    s, lam = spec.input_scale, spec.rbf_lengthscale
    zi = spec.inducing
    centre = zi.mean(axis=0)  # RBF part is translation invariant: centre to cut cancellation
    rbf_shift = spec.input_mean + s * centre
    rbf_inv = 1.0 / (s * lam)
    U = (zi - centre) / lam
    b = math.log(spec.outputscale) - 0.5 * np.sum(U * U, axis=1)
    feats = [U]
    omega = 0.0
    if spec.has_periodic:
        assert spec.period is not None and spec.periodic_lengthscale is not None
        omega = 2.0 * math.pi / spec.period
        kappa = 1.0 / (4.0 * spec.periodic_lengthscale**2)
        theta = zi * s * omega  # = (w_m - input_mean) * omega
        feats += [kappa * np.cos(theta), kappa * np.sin(theta)]
        b = b - N_INPUTS * kappa
    G = np.ascontiguousarray(np.concatenate(feats, axis=1))
    m = spec.n_inducing
    lin_shift = np.zeros(len(LINEAR_DIMS))
    lin_coef = np.zeros(len(LINEAR_DIMS))
    lin_basis = np.zeros((len(LINEAR_DIMS), m))
    if spec.has_linear:
        assert spec.linear_variance is not None and spec.linear_offset is not None
        for i, v in enumerate(LINEAR_DIMS):
            c = spec.linear_offset[i]
            lin_shift[i] = spec.input_mean[v] + c * s[v]
            lin_basis[i] = spec.linear_variance[i] * (zi[:, v] - c) / s[v]
            lin_coef[i] = float(lin_basis[i] @ spec.weights)
    return FoldedPredictor(
        n_inducing=m,
        n_features=G.shape[1],
        periodic=spec.has_periodic,
        linear=spec.has_linear,
        rbf_shift=rbf_shift,
        rbf_inv=rbf_inv,
        input_mean=spec.input_mean.copy(),
        omega=omega,
        G=G,
        b=b,
        weights=spec.weights.copy(),
        output_mean=spec.output_mean,
        lin_shift=lin_shift,
        lin_coef=lin_coef,
        lin_basis=lin_basis,
        domain_low=spec.domain_low.copy(),
        domain_high=spec.domain_high.copy(),
        clamp=spec.clamp,
        variance_matrix=None if spec.variance_matrix is None else spec.variance_matrix.copy(),
        var_threshold=math.inf if spec.std_threshold is None else spec.std_threshold**2,
    )
