"""Exact GP model of the static z disturbance (paper Section 3), float64 throughout.

The model standardises its inputs internally, z = (w - mean) / scale, because w mixes
cm-scale translator positions with um-scale air-mount drifts; the periodic term keeps its
period in metres by handing the same scale to the kernel (see
:meth:`napas_gpt.gp.kernels.RBFPeriodicKernel.set_input_scale`). The target is centred by
its training mean (a fixed offset, not a hyperparameter); the GP prior itself is zero-mean
as in the paper.
"""

from __future__ import annotations

import math
from typing import Any

import gpytorch
import numpy as np
import torch
from torch import Tensor

from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import KERNEL_NAMES, build_kernel, kernel_parts
from napas_gpt.gp.mll import cholesky_with_jitter, exact_mll
from napas_gpt.gp.posterior import PosteriorMean, kernel_hyperparameters, posterior_mean

DTYPE = torch.float64


class StandardisedModel:
    """What the exact and the sparse models share (a mixin of their torch modules).

    Buffers ``input_mean`` / ``input_scale`` (physical units) and ``output_mean`` (N) with
    ``z = (w - input_mean) / input_scale`` and targets centred by ``output_mean``; the
    kernel ``covar_module`` with its parts ``rbf`` / ``linear``; a Gaussian ``likelihood``.
    First in the bases, so :meth:`hyperparameters` overrides gpytorch's generator.
    """

    def _register_standardisation(
        self, input_mean: Tensor, input_scale: Tensor, output_mean: Tensor, kernel_name: str
    ) -> None:
        self.kernel_name = kernel_name
        for name, value in (("input_mean", input_mean), ("input_scale", input_scale)):
            self.register_buffer(name, torch.as_tensor(value, dtype=DTYPE).clone())
        self.register_buffer(
            "output_mean", torch.as_tensor(output_mean, dtype=DTYPE).clone().reshape(())
        )

    def standardisation(self) -> dict[str, Any]:
        """The standardisation and kernel name, as the sparse models' constructor keywords."""
        return {
            "input_mean": self.input_mean,
            "input_scale": self.input_scale,
            "output_mean": self.output_mean,
            "kernel_name": self.kernel_name,
        }

    def standardize(self, w: Tensor | np.ndarray) -> Tensor:
        w = torch.as_tensor(w, dtype=DTYPE, device=self.input_mean.device)
        if w.ndim != 2 or w.shape[-1] != 8:
            raise NapasError(f"inputs must be B x 8 (w in paper order), got shape {tuple(w.shape)}")
        return (w - self.input_mean) / self.input_scale

    def kernel_matrix(self, z1: Tensor, z2: Tensor | None = None) -> Tensor:
        return self.covar_module(z1, z2 if z2 is not None else z1).to_dense()

    def noise_variance(self) -> Tensor:
        return self.likelihood.noise.reshape(())

    def hyperparameters(self) -> dict[str, object]:
        """Hyperparameters in readable form; lengthscales also converted to physical units."""
        return kernel_hyperparameters(
            self.rbf, self.linear, self.noise_variance(), self.input_scale
        )

    @torch.no_grad()
    def _posterior_mean(
        self, inducing_z: Tensor, weights: Tensor, variance_matrix: Tensor | None = None
    ) -> PosteriorMean:
        return posterior_mean(
            self.covar_module,
            self.kernel_name,
            inducing_z,
            weights,
            input_mean=self.input_mean,
            input_scale=self.input_scale,
            output_mean=self.output_mean,
            hyperparameters=self.hyperparameters(),
            variance_matrix=variance_matrix,
        )


class DisturbanceGP(StandardisedModel, gpytorch.models.ExactGP):
    """Exact GP F_z^dist(w) with internal input standardisation, from ``train_w`` (N x 8,
    physical: m, rad), ``train_y`` (N targets ``fz_ff - fz`` in N), a kernel name and a
    lower bound of the noise variance (N^2)."""

    def __init__(
        self,
        train_w: Tensor,
        train_y: Tensor,
        kernel: str = "linear_rbf_periodic",
        *,
        noise_lower_bound: float = 1e-6,
    ) -> None:
        if kernel not in KERNEL_NAMES:
            raise NapasError(f"unknown kernel {kernel!r}; valid kernels: {', '.join(KERNEL_NAMES)}")
        train_w = torch.as_tensor(train_w, dtype=DTYPE)
        train_y = torch.as_tensor(train_y, dtype=DTYPE)
        if train_w.ndim != 2 or train_w.shape[1] != 8:
            raise NapasError(f"training inputs must be N x 8, got {tuple(train_w.shape)}")
        if train_w.shape[0] != train_y.shape[0]:
            raise NapasError(
                f"training inputs have {train_w.shape[0]} rows but targets {train_y.shape[0]}"
            )
        if train_w.shape[0] < 2:
            raise NapasError("need at least 2 training points")
        mean = train_w.mean(0)
        scale = train_w.std(0)
        # A pose channel that never moved (e.g. a user logs zeros) must not divide by zero.
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
        y_mean = train_y.mean()
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=gpytorch.constraints.GreaterThan(noise_lower_bound)
        ).to(DTYPE)
        super().__init__((train_w - mean) / scale, train_y - y_mean, likelihood)
        self._register_standardisation(mean, scale, y_mean, kernel)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = build_kernel(kernel)
        self.rbf, self.linear = kernel_parts(self.covar_module)
        self.rbf.set_input_scale(scale)
        self.to(DTYPE)

    # -- coordinates ---------------------------------------------------------------------
    @property
    def train_z(self) -> Tensor:
        return self.train_inputs[0]

    @property
    def train_y_centered(self) -> Tensor:
        return self.train_targets

    def forward(self, z: Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    # -- training objective --------------------------------------------------------------
    def marginal_log_likelihood(self) -> Tensor:
        """Exact log marginal likelihood / N (fast custom backward, see :mod:`mll`)."""
        # The noise goes in through exact_mll's own argument: no N x N copy for K + s^2 I.
        return exact_mll(
            self.kernel_matrix(self.train_z), self.train_y_centered, self.noise_variance()
        )

    # -- prediction ----------------------------------------------------------------------
    @torch.no_grad()
    def posterior_weights(self) -> Tensor:
        """alpha = (K + s^2 I)^-1 (y - mean), so the posterior mean is k(z*, Z) alpha."""
        z = self.train_z
        K = self.kernel_matrix(z) + self.noise_variance() * torch.eye(
            z.shape[0], dtype=DTYPE, device=z.device
        )
        L, _ = cholesky_with_jitter(K)
        return torch.cholesky_solve(self.train_y_centered.unsqueeze(-1), L).squeeze(-1)

    @torch.no_grad()
    def predict_mean(self, w: Tensor | np.ndarray, *, batch_size: int = 4096) -> np.ndarray:
        """Posterior mean of F_z^dist at physical inputs w (B x 8), in N."""
        alpha = self.posterior_weights()
        z = self.standardize(w)
        out = [
            self.kernel_matrix(z[i : i + batch_size], self.train_z) @ alpha
            for i in range(0, z.shape[0], batch_size)
        ]
        return (torch.cat(out) + self.output_mean).cpu().numpy()

    # -- initialisation from physics -----------------------------------------------------
    def initialize_from_physics(self, *, pitch: float, noise_fraction: float = 0.05) -> None:
        """Start the optimiser near the physical optimum (the likelihood is multimodal).

        * period = the spatial-FFT pitch estimate (m);
        * x, y lengthscales on the pitch scale: p/4 for the plain RBF (it has to resolve
          the ripple itself), ~0.8 p when the periodic term carries the ripple and the RBF
          only the slow magnet-to-magnet modulation;
        * pose lengthscales long (3 standard deviations of the observed drift);
        * signal variance = var(y), noise = ``noise_fraction`` var(y).
        """
        if not pitch > 0 or not math.isfinite(pitch):
            raise NapasError(f"pitch estimate must be a positive length in m, got {pitch}")
        y_var = float(self.train_y_centered.var())
        s = self.input_scale
        ls = torch.full((8,), 3.0, dtype=DTYPE)
        xy_len = 0.8 * pitch if self.rbf.periodic else 0.25 * pitch
        ls[:2] = xy_len / s[:2]
        self.rbf.lengthscale = ls.reshape(1, 8)
        self.rbf.outputscale = y_var
        if self.rbf.periodic:
            self.rbf.period_length = pitch
            self.rbf.periodic_lengthscale = 1.0
        if self.linear is not None:
            self.linear.variance = torch.full(
                (1, self.linear.variance.shape[-1]), 0.1 * y_var, dtype=DTYPE
            )
            with torch.no_grad():
                self.linear.offset.zero_()
        # A tensor, not a Python float: gpytorch's noise setter would round a float
        # through float32 (the start would then be 0.05 var(y) to only ~1e-8).
        self.likelihood.noise = torch.tensor(
            max(
                noise_fraction * y_var,
                2 * self.likelihood.noise_covar.raw_noise_constraint.lower_bound.item(),
            ),
            dtype=DTYPE,
        )

    def posterior_mean(self) -> PosteriorMean:
        """The exact posterior mean in plain arrays: inducing points = all N standardised
        training inputs, weights ``alpha`` (:meth:`posterior_weights`)."""
        return self._posterior_mean(self.train_z, self.posterior_weights())
