r"""Fast exact Gaussian marginal log likelihood (float64, dense Cholesky).

For a zero-mean GP with training covariance :math:`K = K_f + \sigma_e^2 I` (``N x N``)
and targets :math:`\mathbf y`,

.. math::

    \mathcal L = \frac1N\Big(-\tfrac12 \mathbf y^\top K^{-1}\mathbf y
                 - \tfrac12 \log\det K - \tfrac N2 \log 2\pi\Big),

the normalisation of gpytorch's :class:`~gpytorch.mlls.ExactMarginalLogLikelihood`.
With :math:`K = L L^\top` and :math:`\boldsymbol\alpha = K^{-1}\mathbf y` the gradients are

.. math::

    \frac{\partial \mathcal L}{\partial K} = \frac1{2N}\big(\boldsymbol\alpha\boldsymbol\alpha^\top
        - K^{-1}\big), \qquad
    \frac{\partial \mathcal L}{\partial \mathbf y} = -\frac1N \boldsymbol\alpha .

(and :math:`\partial \mathcal L/\partial \sigma_e^2 = \mathrm{tr}\,\partial \mathcal L/\partial K`
when the noise is passed separately). :func:`exact_mll` implements these in a custom
:class:`torch.autograd.Function`: differentiating *through* ``torch.linalg.cholesky`` costs
several ``N x N`` triangular solves and products, :math:`K^{-1}` from
``torch.cholesky_inverse`` one LAPACK ``potri`` (``docs/benchmarks.md``).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from napas_gpt.errors import NapasError

__all__ = ["JITTER_FACTORS", "NumericalWarning", "cholesky_with_jitter", "exact_mll"]

#: Jitter tried in turn, relative to ``mean(diag K)``, when ``K`` is not numerically PD.
JITTER_FACTORS: tuple[float, ...] = (1e-10, 1e-8, 1e-6, 1e-4)


class NumericalWarning(RuntimeWarning):
    """A numerical fix-up (e.g. diagonal jitter) was needed to proceed."""


def _factor_ok(L: Tensor, info: Tensor) -> bool:
    # LAPACK can return info == 0 for NaN/inf input, so also check the factor. The diagonal
    # suffices: L[i, i] = sqrt(K[i, i] - sum_k L[i, k]^2) turns any non-finite entry of row i
    # into NaN, and it costs N instead of N^2 work.
    # One host read (one device sync on a GPU) for both checks.
    return bool((info == 0).all() & torch.isfinite(L.diagonal(dim1=-2, dim2=-1)).all())


def cholesky_with_jitter(K: Tensor) -> tuple[Tensor, float]:
    r"""Lower Cholesky factor of ``K`` (``... x N x N``), adding diagonal jitter if needed.

    Tries :math:`K` first, then :math:`K + \epsilon\,\overline{\mathrm{diag}\,K}\, I` for
    :math:`\epsilon` in :data:`JITTER_FACTORS`, where :math:`\overline{\mathrm{diag}\,K}` is the
    mean of the diagonal (over all batches), so the jitter is relative to the signal scale.
    A :class:`NumericalWarning` names the jitter used.

    :returns: ``(L, jitter)`` with ``L @ L.mT == K + jitter * I`` and ``jitter`` the absolute
        value added to the diagonal (``0.0`` when none was needed).
    :raises NapasError: ``K`` is not positive definite even with the largest jitter.
    """
    if K.dim() < 2 or K.shape[-1] != K.shape[-2]:
        raise ValueError(f"K must be a (batch of) square matrices, got shape {tuple(K.shape)}")
    L, info = torch.linalg.cholesky_ex(K)
    if _factor_ok(L, info):
        return L, 0.0

    mean_diag = float(K.diagonal(dim1=-2, dim2=-1).mean())
    if math.isfinite(mean_diag) and mean_diag > 0.0:
        eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
        for factor in JITTER_FACTORS:
            jitter = factor * mean_diag
            L, info = torch.linalg.cholesky_ex(K + jitter * eye)
            if _factor_ok(L, info):
                warnings.warn(
                    f"covariance not positive definite; added jitter {jitter:.3g} "
                    f"({factor:g} x mean diagonal) to the diagonal",
                    NumericalWarning,
                    stacklevel=2,
                )
                return L, jitter
    raise NapasError(
        "covariance is not positive definite even with jitter "
        f"{JITTER_FACTORS[-1]:g} x mean diagonal (mean diagonal {mean_diag:.3g}); "
        "check the data for duplicated/non-finite rows and the noise and kernel hyperparameters"
    )


class _ExactMLL(torch.autograd.Function):
    """Custom autograd for :func:`exact_mll` (see the module docstring for the math)."""

    @staticmethod
    def forward(ctx, K: Tensor, y: Tensor, noise: Tensor | None) -> Tensor:  # type: ignore[override]
        n = y.shape[-1]
        if noise is not None:
            # One copy + N adds, instead of the ~5 N x N passes of `K + noise * eye(N)` and
            # its backward (eye, product, sum, and grad * eye, sum).
            K = K.clone()
            K.diagonal().add_(noise.reshape(()))
        L, _ = cholesky_with_jitter(K)
        alpha = torch.cholesky_solve(y.unsqueeze(-1), L).squeeze(-1)
        quad = y.dot(alpha)
        logdet = 2.0 * L.diagonal().log().sum()
        value = (-0.5 * quad - 0.5 * logdet - 0.5 * n * math.log(2.0 * math.pi)) / n
        ctx.save_for_backward(L, alpha)
        ctx.noise_shape = None if noise is None else noise.shape
        return value

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        L, alpha = ctx.saved_tensors
        n = alpha.shape[-1]
        grad_K = grad_y = grad_noise = None
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[2]:
            # potri returns an exactly symmetric K^{-1}; alpha alpha^T is symmetric too, so the
            # gradient is symmetric (the convention of torch's own cholesky backward).
            # In place on the fresh K^{-1}: each N x N temporary costs ~100 MB at N = 3600.
            # Scale afterwards, not via addr_'s alpha: fma(c a_i, a_j, .) != fma(c a_j, a_i, .)
            # would break the exact symmetry.
            grad_K = torch.cholesky_inverse(L).addr_(alpha, alpha, beta=-1.0, alpha=1.0)
            grad_K.mul_(grad_out * (0.5 / n))
            if ctx.needs_input_grad[2]:
                # d/d(noise) of f(K + noise I) = trace(df/dK)
                grad_noise = grad_K.diagonal().sum().reshape(ctx.noise_shape)
            if not ctx.needs_input_grad[0]:
                grad_K = None
        if ctx.needs_input_grad[1]:
            grad_y = alpha * (-grad_out / n)
        return grad_K, grad_y, grad_noise


def exact_mll(K: Tensor, y: Tensor, noise: Tensor | float | None = None) -> Tensor:
    r"""Exact Gaussian log marginal likelihood divided by ``N`` (module docstring), with
    fast gradients.

    :param K: ``N x N`` covariance of ``y``, including the noise on its diagonal unless
        ``noise`` is given; only its lower triangle is read (it must be symmetric). Jitter is
        added with a :class:`NumericalWarning` if it is not numerically positive definite.
    :param y: ``N`` targets (minus the prior mean).
    :param noise: optional noise variance :math:`\sigma_e^2` (one element) to add to the
        diagonal, i.e. ``exact_mll(K, y, noise) == exact_mll(K + noise * I, y)``, but cheaper
        (no ``N x N`` identity forward or backward); differentiable.
    :returns: scalar tensor, differentiable w.r.t. ``K``, ``y`` and ``noise``.
    :raises NapasError: ``K`` is not positive definite even with jitter.
    """
    if K.dim() != 2 or y.dim() != 1 or K.shape != (y.shape[0], y.shape[0]):
        raise ValueError(
            f"exact_mll expects K (N x N) and y (N,), got {tuple(K.shape)} and {tuple(y.shape)}"
        )
    if K.dtype != y.dtype:
        raise ValueError(f"K and y must share a dtype, got {K.dtype} and {y.dtype}")
    if noise is not None:
        noise = torch.as_tensor(noise, dtype=K.dtype, device=K.device)
        if noise.numel() != 1:
            raise ValueError(f"noise must have one element, got shape {tuple(noise.shape)}")
    return _ExactMLL.apply(K, y, noise)
