r"""A GP posterior mean in plain float64 arrays: what the GP stage hands to the exporters.

Both the exact GP (inducing points = all N training inputs, weights
:math:`\alpha = (K + s^2 I)^{-1}(\mathbf y - \bar y)`) and the sparse SR/SGPR models
(M inducing points, SR weights) have the posterior mean

.. math::

    m(w) = \bar y + \sum_m \mathrm{weights}_m\, k(z(w), Z_m), \qquad
    z(w) = (w - \mathrm{input\_mean}) / \mathrm{input\_scale},

with the kernel of paper eq. 9 in standardised coordinates. :class:`PosteriorMean` holds
exactly those numbers, no gpytorch objects, so the export stage never reaches back into
the models.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gpytorch.kernels import Kernel
from torch import Tensor

from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import OffsetLinearKernel, RBFPeriodicKernel, kernel_parts


@dataclass(kw_only=True)
class PosteriorFields:
    r"""The numbers of the posterior mean :math:`m(w)` of the module docstring, float64
    numpy: the one home of what :class:`PosteriorMean` (GP side) and
    :class:`~napas_gpt.export.spec.PredictorSpec` (export side) share.

    Attributes:
        kernel: ``rbf``, ``linear_rbf`` or ``linear_rbf_periodic``.
        input_mean, input_scale: (8,) standardisation, physical units (m, rad).
        output_mean: N, added to the prediction.
        inducing: (M, 8) standardised inducing points.
        weights: (M,) posterior-mean weights.
        outputscale: :math:`\sigma_1^2` (N^2).
        rbf_lengthscale: (8,) RBF lengthscales :math:`\lambda_v`, standardised units.
        period, periodic_lengthscale: :math:`p` (m) and :math:`\lambda_{\sin}` of the
            periodic term (None without it).
        linear_variance, linear_offset: :math:`\sigma_v^2` and :math:`c_v` (standardised)
            of the linear term (None without it).
        variance_matrix: optional (M, M) ``V`` of the latent variance ``k_*^T V k_*``.
    """

    kernel: str
    input_mean: np.ndarray
    input_scale: np.ndarray
    output_mean: float
    inducing: np.ndarray
    weights: np.ndarray
    outputscale: float
    rbf_lengthscale: np.ndarray
    period: float | None = None
    periodic_lengthscale: float | None = None
    linear_variance: np.ndarray | None = None
    linear_offset: np.ndarray | None = None
    variance_matrix: np.ndarray | None = None

    @property
    def n_inducing(self) -> int:
        """Number of inducing points M."""
        return int(self.inducing.shape[0])


@dataclass(kw_only=True)
class PosteriorMean(PosteriorFields):
    """Posterior-mean predictor of one GP (:class:`PosteriorFields`), plus ``linear_dims``
    (input columns of the linear term, empty without it) and ``hyperparameters`` (the
    readable layout of :func:`kernel_hyperparameters`)."""

    hyperparameters: dict[str, Any]
    linear_dims: tuple[int, ...] = ()

    @property
    def rbf_lengthscale_physical(self) -> np.ndarray:
        """(8,) RBF lengthscales in physical units (m, rad)."""
        return self.rbf_lengthscale * self.input_scale


def _np(t: Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy().copy()


def kernel_hyperparameters(
    rbf: RBFPeriodicKernel,
    linear: OffsetLinearKernel | None,
    noise: Tensor,
    input_scale: Tensor,
) -> dict[str, object]:
    """Hyperparameters in readable form; lengthscales also in physical units."""
    s = input_scale.detach().cpu()
    lam = rbf.lengthscale.detach().reshape(-1).cpu()
    out: dict[str, object] = {
        "noise_variance_N2": float(noise.detach()),
        "outputscale_N2": float(rbf.outputscale.detach()),
        "rbf_lengthscale_standardized": lam.tolist(),
        "rbf_lengthscale_physical": (lam * s).tolist(),
    }
    if rbf.periodic:
        out["period_m"] = float(rbf.period_length.detach())
        out["periodic_lengthscale"] = float(rbf.periodic_lengthscale.detach())
    if linear is not None:
        out["linear_variance_standardized"] = linear.variance.detach().reshape(-1).cpu().tolist()
        out["linear_offset_standardized"] = linear.offset.detach().reshape(-1).cpu().tolist()
    return out


@torch.no_grad()
def posterior_mean(
    kernel: Kernel,
    kernel_name: str,
    inducing_z: Tensor,
    weights: Tensor,
    *,
    input_mean: Tensor,
    input_scale: Tensor,
    output_mean: Tensor,
    hyperparameters: dict[str, Any],
    variance_matrix: Tensor | None = None,
) -> PosteriorMean:
    """Read the kernel's numbers into a :class:`PosteriorMean`.

    Raises:
        NapasError: the periodic term's input scale is not the model's standardisation
            (the mean would then not be eq. 9 in these coordinates).
    """
    rbf, lin = kernel_parts(kernel)
    if rbf.periodic and not torch.allclose(
        rbf.input_scale.reshape(-1), input_scale.reshape(-1), rtol=1e-12, atol=0.0
    ):
        raise NapasError("kernel input_scale differs from the model's standardisation scale")
    fields: dict[str, Any] = {}
    if rbf.periodic:
        fields["period"] = float(rbf.period_length)
        fields["periodic_lengthscale"] = float(rbf.periodic_lengthscale)
    if lin is not None:
        dims = tuple(int(d) for d in lin.active_dims.tolist())
        fields["linear_dims"] = dims
        fields["linear_variance"] = _np(lin.variance.reshape(-1).expand(len(dims)))
        fields["linear_offset"] = _np(lin.offset.reshape(-1).expand(len(dims)))
    if variance_matrix is not None:
        fields["variance_matrix"] = _np(variance_matrix)
    return PosteriorMean(
        kernel=kernel_name,
        input_mean=_np(input_mean),
        input_scale=_np(input_scale),
        output_mean=float(output_mean),
        inducing=_np(inducing_z),
        weights=_np(weights),
        outputscale=float(rbf.outputscale),
        rbf_lengthscale=_np(rbf.lengthscale.reshape(-1)),
        hyperparameters=dict(hyperparameters),
        **fields,
    )
