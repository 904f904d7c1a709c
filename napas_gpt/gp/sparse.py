r"""Sparse GP predictors of the z disturbance: Subset of Regressors (SR) and SGPR, float64.

Both work in the standardised coordinates of :class:`~napas_gpt.gp.models.DisturbanceGP`
(``z = (w - input_mean) / input_scale``, target centred by ``output_mean``) and reuse its
kernel (:mod:`napas_gpt.gp.kernels`). Notation: ``X`` (N x 8) training inputs, ``Z``
(M x 8) inducing points, ``y`` centred targets, :math:`s^2` the noise variance,
:math:`K_{AB} = k(A, B)`.

**Subset of Regressors** (Rasmussen & Williams 2006, Section 8.3.1; the paper's Section 4
predictor). The latent function is restricted to :math:`f(x) = k(x, Z)\,\mathbf w_u` with
prior :math:`\mathbf w_u \sim N(0, K_{ZZ}^{-1})`, i.e. covariance
:math:`Q_{ab} = K_{aZ} K_{ZZ}^{-1} K_{Zb}`. Its posterior is

.. math::

    m(x_*) = k(x_*, Z)\,\mathbf w, \qquad
    \mathbf w = (K_{ZX} K_{XZ} + s^2 K_{ZZ})^{-1} K_{ZX}\mathbf y, \qquad
    \operatorname{var} f(x_*) = k_*^\top V k_*, \quad
    V = s^2 (K_{ZX} K_{XZ} + s^2 K_{ZZ})^{-1}.

It is computed without forming that (badly conditioned) normal matrix: with
:math:`L_Z L_Z^\top = K_{ZZ}` (+ jitter only if needed), :math:`A = L_Z^{-1} K_{ZX}` and
:math:`L_B L_B^\top = B = A A^\top + s^2 I` (eigenvalues :math:`\ge s^2`, so always
well conditioned),

.. math::

    K_{ZX} K_{XZ} + s^2 K_{ZZ} = L_Z B L_Z^\top
    \;\Rightarrow\;
    \mathbf w = L_Z^{-\top} L_B^{-\top} \mathbf c,\quad \mathbf c = L_B^{-1} A \mathbf y,
    \qquad V = s^2 R^\top R,\quad R = L_B^{-1} L_Z^{-1}.

The SR marginal likelihood :math:`\log N(\mathbf y \mid 0, Q_{XX} + s^2 I)` uses
:math:`Q_{XX} = A^\top A`, Woodbury and the determinant lemma (O(N M^2)):

.. math::

    \mathbf y^\top (A^\top A + s^2 I)^{-1} \mathbf y = (\mathbf y^\top \mathbf y
        - \mathbf c^\top \mathbf c) / s^2, \qquad
    \log\det(A^\top A + s^2 I) = (N - M)\log s^2 + 2 \textstyle\sum_i \log (L_B)_{ii}.

SR's predictive variance is *overconfident*: it goes to 0 (not to the prior variance) far
from the inducing points, so :meth:`SubsetOfRegressors.predict` warns when asked for it and
the exported spec leaves it out unless explicitly requested.

**SGPR** (Titsias 2009, :class:`gpytorch.kernels.InducingPointKernel`) maximises the
collapsed bound :math:`\log N(\mathbf y\mid 0, Q_{XX} + s^2 I) - \operatorname{tr}(K_{XX} -
Q_{XX})/2s^2` over the hyperparameters *and* ``Z``; its posterior mean is the SR/DTC mean
above, which is how it is exported (:meth:`SparseGPR.to_subset_of_regressors`).
:meth:`SparseGPR.predict_mean` turns off gpytorch's eval-mode diagonal (FITC-like)
correction, which would change the mean slightly.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from typing import Any

import gpytorch
import numpy as np
import torch
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import GaussianLikelihood
from torch import Tensor

from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import kernel_parts
from napas_gpt.gp.mll import cholesky_with_jitter
from napas_gpt.gp.models import DTYPE, DisturbanceGP, StandardisedModel
from napas_gpt.gp.posterior import PosteriorMean
from napas_gpt.progress import progress_bar

__all__ = [
    "SparseGPR",
    "SubsetOfRegressors",
    "adam_loop",
    "check_finite_params",
    "check_num_inducing",
    "fit_sgpr",
    "fit_sr_hyperparameters",
]


def check_num_inducing(m: int, n: int) -> int:
    """Validate the number of inducing points ``m`` against ``n`` training points."""
    if isinstance(m, bool) or int(m) != m:
        raise NapasError(f"num_inducing must be an integer, got {m!r}")
    m = int(m)
    if m < 1:
        raise NapasError(f"num_inducing M={m} must be >= 1")
    if m > n:
        raise NapasError(f"num_inducing M={m} exceeds the N={n} training points")
    return m


def check_finite_params(module: torch.nn.Module, what: str) -> None:
    """NapasError naming ``what`` and the parameter if a hyperparameter is NaN or Inf.

    One host read for all parameters (a single device sync on a GPU, where this runs
    every training step); the per-parameter search only once something is wrong."""
    named = list(module.named_parameters())
    if not named or bool(torch.stack([torch.isfinite(p).all() for _, p in named]).all()):
        return
    for name, p in named:
        if not bool(torch.isfinite(p).all()):
            raise NapasError(f"{what}: hyperparameter {name} is not finite ({p.detach().tolist()})")


def _check_inducing(z: Tensor, n: int) -> Tensor:
    z = torch.as_tensor(z, dtype=DTYPE)
    if z.ndim != 2 or z.shape[1] != 8:
        raise NapasError(f"inducing points must be M x 8 (standardised), got {tuple(z.shape)}")
    check_num_inducing(z.shape[0], n)
    if not bool(torch.isfinite(z).all()):
        raise NapasError("inducing points contain NaN/Inf")
    return z


class SubsetOfRegressors(StandardisedModel, torch.nn.Module):
    r"""Subset-of-Regressors GP (see the module docstring for the math).

    ``kernel`` (a :func:`~napas_gpt.gp.kernels.build_kernel` structure) and ``likelihood``
    (noise :math:`s^2`) are used as is (:meth:`from_exact` copies them); ``inducing_z``
    (M x 8), ``train_z`` (N x 8) standardised, ``train_y_centered`` (N); the
    standardisation and ``kernel_name`` as in :class:`DisturbanceGP`.

    Raises:
        NapasError: M < 1, M > N, bad shapes or non-finite hyperparameters.
    """

    def __init__(
        self,
        kernel: Kernel,
        likelihood: GaussianLikelihood,
        inducing_z: Tensor,
        train_z: Tensor,
        train_y_centered: Tensor,
        *,
        input_mean: Tensor,
        input_scale: Tensor,
        output_mean: Tensor,
        kernel_name: str,
    ) -> None:
        super().__init__()
        train_z = torch.as_tensor(train_z, dtype=DTYPE)
        train_y_centered = torch.as_tensor(train_y_centered, dtype=DTYPE)
        if (
            train_z.ndim != 2
            or train_z.shape[1] != 8
            or train_y_centered.shape != train_z.shape[:1]
        ):
            raise NapasError(
                f"SR training data must be N x 8 and N, got {tuple(train_z.shape)} and "
                f"{tuple(train_y_centered.shape)}"
            )
        inducing_z = _check_inducing(inducing_z, train_z.shape[0])
        self.covar_module = kernel
        self.likelihood = likelihood
        self.rbf, self.linear = kernel_parts(kernel)
        self.register_buffer("inducing_z", inducing_z.clone())
        self.register_buffer("train_z", train_z.clone())
        self.register_buffer("train_y_centered", train_y_centered.clone())
        self._register_standardisation(input_mean, input_scale, output_mean, kernel_name)
        self._warned_std = False
        check_finite_params(self, "SR model")

    # -- construction --------------------------------------------------------------------
    @classmethod
    def from_exact(
        cls, model: DisturbanceGP, inducing_z: Tensor, *, share: bool = False
    ) -> SubsetOfRegressors:
        """SR with the exact model's hyperparameters, training data and standardisation.

        ``share=False`` (default) deep-copies the kernel and likelihood, so training the SR
        hyperparameters never alters ``model``; ``share=True`` uses them live.
        """
        kernel = model.covar_module if share else copy.deepcopy(model.covar_module)
        lik = model.likelihood if share else copy.deepcopy(model.likelihood)
        return cls(
            kernel,
            lik,
            inducing_z,
            model.train_z.detach(),
            model.train_y_centered.detach(),
            **model.standardisation(),
        )

    # -- basics --------------------------------------------------------------------------
    @property
    def num_inducing(self) -> int:
        return int(self.inducing_z.shape[0])

    # -- the factorisation everything uses -----------------------------------------------
    def _factors(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(L_Z, A, L_B, s^2)`` of the module docstring (differentiable)."""
        check_finite_params(self, "SR model")
        z, x = self.inducing_z, self.train_z
        L_z, _ = cholesky_with_jitter(self.kernel_matrix(z))
        A = torch.linalg.solve_triangular(L_z, self.kernel_matrix(z, x), upper=False)
        s2 = self.noise_variance()
        eye = torch.eye(A.shape[0], dtype=A.dtype, device=A.device)
        # B's eigenvalues are >= s^2 > 0: only absurd hyperparameters need jitter here.
        L_b, _ = cholesky_with_jitter(A @ A.mT + s2 * eye)
        return L_z, A, L_b, s2

    def marginal_log_likelihood(self) -> Tensor:
        r"""SR log marginal likelihood per point, :math:`\log N(y\mid 0, Q_{XX}+s^2 I)/N`."""
        L_z, A, L_b, s2 = self._factors()
        y = self.train_y_centered
        n, m = y.shape[0], A.shape[0]
        c = torch.linalg.solve_triangular(L_b, (A @ y).unsqueeze(-1), upper=False).squeeze(-1)
        quad = (y.dot(y) - c.dot(c)) / s2
        logdet = (n - m) * s2.log() + 2.0 * L_b.diagonal().log().sum()
        return (-0.5 * quad - 0.5 * logdet - 0.5 * n * math.log(2.0 * math.pi)) / n

    @torch.no_grad()
    def posterior_weights(self) -> Tensor:
        r""":math:`\mathbf w = (K_{ZX}K_{XZ} + s^2 K_{ZZ})^{-1} K_{ZX}\mathbf y` (M,)."""
        L_z, A, L_b, _ = self._factors()
        c = torch.linalg.solve_triangular(
            L_b, (A @ self.train_y_centered).unsqueeze(-1), upper=False
        )
        v = torch.linalg.solve_triangular(L_b.mT, c, upper=True)
        return torch.linalg.solve_triangular(L_z.mT, v, upper=True).squeeze(-1)

    @torch.no_grad()
    def variance_matrix(self) -> Tensor:
        r""":math:`V = s^2 (K_{ZX}K_{XZ} + s^2 K_{ZZ})^{-1} = s^2 R^\top R` (M x M, PSD)."""
        L_z, _, L_b, s2 = self._factors()
        eye = torch.eye(L_z.shape[0], dtype=DTYPE, device=L_z.device)
        R = torch.linalg.solve_triangular(
            L_b, torch.linalg.solve_triangular(L_z, eye, upper=False), upper=False
        )
        return s2 * (R.mT @ R)

    # -- prediction ----------------------------------------------------------------------
    @torch.no_grad()
    def predict(
        self,
        w: Tensor | np.ndarray,
        *,
        return_std: bool = False,
        include_noise: bool = False,
        batch_size: int = 4096,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Posterior mean (B,) in N at physical inputs ``w`` (B x 8); with ``return_std``
        also the SR predictive std (latent, or of an observation with ``include_noise``).

        The SR std is overconfident (-> 0 far from the inducing points, where the exact GP
        returns to the prior std); a UserWarning says so once per model.
        """
        weights = self.posterior_weights()
        V = self.variance_matrix() if return_std else None
        if return_std and not self._warned_std:
            warnings.warn(
                "SR predictive variance is overconfident: it shrinks to 0 far from the "
                "inducing points instead of returning to the prior variance; do not use it "
                "for out-of-domain detection (use the training-domain box)",
                UserWarning,
                stacklevel=2,
            )
            self._warned_std = True
        z = self.standardize(w)
        means, stds = [], []
        for i in range(0, z.shape[0], batch_size):
            k = self.kernel_matrix(z[i : i + batch_size], self.inducing_z)
            means.append(k @ weights)
            if V is not None:
                var = ((k @ V) * k).sum(-1).clamp_min(0.0)
                if include_noise:
                    var = var + self.noise_variance()
                stds.append(var.sqrt())
        mean = (torch.cat(means) + self.output_mean).cpu().numpy()
        if not return_std:
            return mean
        return mean, torch.cat(stds).cpu().numpy()

    def posterior_mean(self, *, include_variance: bool = False) -> PosteriorMean:
        """This SR posterior mean in plain arrays (weights solved once); with
        ``include_variance`` also ``V`` (off by default: the SR variance cannot flag
        far-away inputs, see :meth:`predict`)."""
        return self._posterior_mean(
            self.inducing_z,
            self.posterior_weights(),
            self.variance_matrix() if include_variance else None,
        )


def adam_loop(
    state_of: torch.nn.Module, loss_fn: Any, steps: int, lr: float, *, label: str, progress: bool
) -> list[float]:
    """Adam on ``loss_fn`` over the trainable parameters of ``state_of``; a non-finite loss
    restores its last good state and raises."""
    if steps < 0 or not lr > 0:
        raise NapasError(f"{label}: need steps >= 0 and lr > 0, got steps={steps}, lr={lr}")
    opt = torch.optim.Adam([p for p in state_of.parameters() if p.requires_grad], lr=lr)
    history: list[float] = []
    last_good = copy.deepcopy(state_of.state_dict())
    bar = progress_bar(range(steps), desc=label, enabled=progress)
    for it in bar:
        opt.zero_grad(set_to_none=True)
        try:
            loss = loss_fn()
        except RuntimeError as err:  # gpytorch's NotPSDError and LAPACK failures
            state_of.load_state_dict(last_good)
            raise NapasError(
                f"{label} failed at iteration {it}: {str(err).splitlines()[0][:200]}"
            ) from None
        value = float(loss.detach())
        if not math.isfinite(value):
            state_of.load_state_dict(last_good)
            raise NapasError(
                f"{label} diverged: loss is {value} at iteration {it} (try a smaller lr)"
            )
        history.append(value)
        last_good = copy.deepcopy(state_of.state_dict())
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{value:.4f}", refresh=False)
    bar.close()
    # Adam stepped once past the last evaluated loss; keep that step only if it is finite.
    with torch.no_grad():
        try:
            final = float(loss_fn())
        except (NapasError, RuntimeError):
            final = math.nan
    if not math.isfinite(final):
        state_of.load_state_dict(last_good)
    return history


def _maximise(
    model: Any, objective: Any, steps: int, lr: float, name: str, progress: bool
) -> list[float]:
    """:func:`adam_loop` on ``-objective()`` of a sparse model, labelled ``name`` and its
    number of inducing points M."""
    label = f"{name} (M={model.num_inducing})"
    return adam_loop(model, lambda: -objective(), steps, lr, label=label, progress=progress)


def fit_sr_hyperparameters(
    model: SubsetOfRegressors, steps: int = 100, lr: float = 0.01, *, progress: bool = False
) -> list[float]:
    """Maximise the SR marginal likelihood over the kernel and noise hyperparameters
    (inducing points fixed) with Adam, in place. Returns the loss (-mll/N) history."""
    model.train()
    return _maximise(model, model.marginal_log_likelihood, steps, lr, "SR hypers", progress)


class SparseGPR(StandardisedModel, gpytorch.models.ExactGP):
    """SGPR (Titsias' collapsed bound) via :class:`gpytorch.kernels.InducingPointKernel`.

    Arguments as for :class:`SubsetOfRegressors`; ``base_kernel`` is the covariance being
    approximated, ``inducing_z`` the initial points (copied, then learned).
    """

    def __init__(
        self,
        train_z: Tensor,
        train_y_centered: Tensor,
        base_kernel: Kernel,
        likelihood: GaussianLikelihood,
        inducing_z: Tensor,
        *,
        input_mean: Tensor,
        input_scale: Tensor,
        output_mean: Tensor,
        kernel_name: str,
    ) -> None:
        train_z = torch.as_tensor(train_z, dtype=DTYPE)
        inducing_z = _check_inducing(inducing_z, train_z.shape[0])
        super().__init__(train_z, torch.as_tensor(train_y_centered, dtype=DTYPE), likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.base_covar_module = base_kernel
        self.covar_module = gpytorch.kernels.InducingPointKernel(
            base_kernel, inducing_points=inducing_z.clone(), likelihood=likelihood
        )
        self.rbf, self.linear = kernel_parts(base_kernel)
        self._register_standardisation(input_mean, input_scale, output_mean, kernel_name)
        self.to(DTYPE)
        check_finite_params(self, "SGPR model")

    @classmethod
    def from_exact(cls, model: DisturbanceGP, inducing_z: Tensor) -> SparseGPR:
        """SGPR started at the exact model's hyperparameters (copied, ``model`` unchanged)."""
        return cls(
            model.train_z.detach(),
            model.train_y_centered.detach(),
            copy.deepcopy(model.covar_module),
            copy.deepcopy(model.likelihood),
            inducing_z,
            **model.standardisation(),
        )

    @property
    def train_z(self) -> Tensor:
        return self.train_inputs[0]

    @property
    def inducing_z(self) -> Tensor:
        return self.covar_module.inducing_points

    @property
    def num_inducing(self) -> int:
        return int(self.inducing_z.shape[0])

    def forward(self, z: Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    def collapsed_bound(self) -> Tensor:
        """Titsias' collapsed lower bound on the log marginal likelihood, per point."""
        self.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(self.likelihood, self)
        return mll(self(self.train_z), self.train_targets)

    @torch.no_grad()
    def predict_mean(self, w: Tensor | np.ndarray) -> np.ndarray:
        """gpytorch's eval-mode SGPR posterior mean at physical ``w`` (B x 8), in N
        (diagonal correction off: the Titsias/DTC mean, which the SR export reproduces)."""
        self.eval()
        z = self.standardize(w)
        with (
            gpytorch.settings.sgpr_diagonal_correction(False),
            gpytorch.settings.fast_pred_var(False),
        ):
            mean = self(z).mean
        return (mean + self.output_mean).cpu().numpy()

    def to_subset_of_regressors(self) -> SubsetOfRegressors:
        """The SR model with the learned inducing points and hyperparameters (copies)."""
        return SubsetOfRegressors(
            copy.deepcopy(self.base_covar_module),
            copy.deepcopy(self.likelihood),
            self.inducing_z.detach(),
            self.train_z.detach(),
            self.train_targets.detach(),
            **self.standardisation(),
        )


def fit_sgpr(
    model: SparseGPR,
    iters: int = 300,
    lr: float = 0.01,
    *,
    progress: bool = False,
    train_inducing: bool = True,
) -> tuple[list[float], float]:
    """Maximise the collapsed bound over hyperparameters (and inducing points unless
    ``train_inducing=False``) with Adam, in place. Returns (loss history, seconds)."""
    t0 = time.perf_counter()
    model.covar_module.inducing_points.requires_grad_(train_inducing)
    history = _maximise(model, model.collapsed_bound, iters, lr, "SGPR", progress)
    model.eval()
    return history, time.perf_counter() - t0
