"""Tests of the parity oracle (napas_gpt.export.oracle) against independent computations.

Every exported format is checked against the oracle (the other ``tests/export`` modules),
so here the oracle itself is checked: its kernel against gpytorch's stock kernels in the
standardised coordinates (``test_spec.py`` checks it against eq. 9 in physical units), its
mean against gpytorch's exact-GP prediction, its std against the subset-of-regressors
variance written as an exact GP on the degenerate kernel (Rasmussen & Williams 2006,
Section 8.3.1), and its domain rule sample by sample.
"""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.kernels import LinearKernel, PeriodicKernel, RBFKernel, ScaleKernel
from spec_helpers import MEAN, SCALE, in_domain_inputs, make_spec

from napas_gpt.errors import NapasError
from napas_gpt.export import KERNELS, PredictorSpec
from napas_gpt.export.oracle import (
    reference_kernel,
    reference_out_of_domain,
    reference_predict,
    reference_std,
)

# Small dense ops: intra-op threads only add contention on a shared machine.
pytestmark = pytest.mark.usefixtures("single_thread")

DT = torch.float64


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(a, dtype=DT)


def stock_kernel(spec: PredictorSpec, z1: np.ndarray, z2: np.ndarray) -> np.ndarray:
    r"""The spec's kernel from gpytorch's own kernels, in standardised coordinates.

    :class:`PeriodicKernel` is :math:`\exp(-2 \sum_v \sin^2(\pi d_v / p_v) / l)`: the
    paper's term :math:`\sum_v \sin^2(\pi d_v s_v / p) / (2 \lambda_{\sin}^2)` is
    ``p_v = p / s_v`` and ``l = 4 lambda_sin^2``. The linear offset is a shift of the
    inputs of a plain :class:`LinearKernel` with per-dimension variances.
    """
    rbf = RBFKernel(ard_num_dims=8).to(DT)
    rbf.lengthscale = _t(spec.rbf_lengthscale).reshape(1, 8)
    base = rbf
    if spec.has_periodic:
        per = PeriodicKernel(ard_num_dims=8).to(DT)
        per.period_length = _t(spec.period / spec.input_scale).reshape(1, 8)
        per.lengthscale = torch.full((1, 8), 4.0 * spec.periodic_lengthscale**2, dtype=DT)
        base = rbf * per
    scaled = ScaleKernel(base).to(DT)
    scaled.outputscale = torch.tensor(spec.outputscale, dtype=DT)
    with torch.no_grad():
        k = scaled(_t(z1), _t(z2)).to_dense()
        if spec.has_linear:
            lin = LinearKernel(ard_num_dims=2, active_dims=(0, 1)).to(DT)
            lin.variance = _t(spec.linear_variance).reshape(1, 2)
            shift = np.zeros(8)
            shift[:2] = spec.linear_offset
            k = k + lin(_t(z1 - shift), _t(z2 - shift)).to_dense()
    return k.numpy()


# ---------------------------------------------------------------------- kernel and mean
@pytest.mark.parametrize("kernel", KERNELS)
def test_kernel_is_gpytorchs_stock_kernel(kernel):
    """All three structures, 600 inputs (more than the oracle's 256-row blocks)."""
    spec = make_spec(kernel, m=30, seed=2, outputscale=2.3)
    w = in_domain_inputs(600, seed=3)
    k = reference_kernel(spec, w)
    assert k.shape == (600, 30) and k.dtype == np.float64
    z = (w - spec.input_mean) / spec.input_scale
    k_ref = stock_kernel(spec, z, spec.inducing)
    np.testing.assert_allclose(k, k_ref, rtol=1e-11, atol=1e-13 * np.abs(k_ref).max())


def test_periodic_term_uses_the_physical_period():
    """Shifting an input by one period p in x (physical metres) leaves the stationary part
    unchanged: with the rbf lengthscale made huge only the linear term moves, by exactly
    ``sigma_x^2 (p / s_x) (z'_x - c_x)``."""
    spec = make_spec("linear_rbf_periodic", m=6, seed=4, rbf_lengthscale=np.full(8, 1e7))
    w = in_domain_inputs(5, seed=5)
    shifted = w.copy()
    shifted[:, 0] += spec.period
    dk = reference_kernel(spec, shifted) - reference_kernel(spec, w)
    expected = (
        spec.linear_variance[0]
        * (spec.period / spec.input_scale[0])
        * (spec.inducing[:, 0] - spec.linear_offset[0])
    )
    np.testing.assert_allclose(dk, np.broadcast_to(expected, dk.shape), rtol=1e-6, atol=1e-9)
    half = w.copy()
    half[:, 0] += 0.5 * spec.period  # half a period: the periodic term does change
    assert np.max(np.abs(reference_kernel(spec, half) - reference_kernel(spec, w))) > 0.1


class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, kernel):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def test_mean_with_exact_weights_is_gpytorchs_exact_gp_prediction():
    """A spec holding the exact GP (inducing = standardised training inputs, weights
    ``(K + s^2 I)^-1 (y - ybar)``): ``reference_predict`` is ``likelihood(model(z)).mean``
    of a stock gpytorch ExactGP on the same data, plus ``ybar``."""
    rng = np.random.default_rng(6)
    n, s2 = 40, 0.05
    w_train = MEAN + rng.uniform(-2, 2, (n, 8)) * SCALE
    y = np.sin(w_train[:, 0] / 0.01) + 3.0 + 0.1 * rng.standard_normal(n)
    mean, scale, ybar = w_train.mean(0), w_train.std(0), y.mean()
    z_train = (w_train - mean) / scale
    spec0 = make_spec("rbf", m=n, seed=7, input_mean=mean, input_scale=scale, inducing=z_train)
    K = stock_kernel(spec0, z_train, z_train)
    alpha = np.linalg.solve(K + s2 * np.eye(n), y - ybar)
    spec = make_spec(
        "rbf", m=n, seed=7, input_mean=mean, input_scale=scale, inducing=z_train,
        output_mean=ybar, weights=alpha,
    )  # fmt: skip
    kernel = ScaleKernel(RBFKernel(ard_num_dims=8)).to(DT)
    kernel.base_kernel.lengthscale = _t(spec.rbf_lengthscale).reshape(1, 8)
    kernel.outputscale = torch.tensor(spec.outputscale, dtype=DT)
    likelihood = gpytorch.likelihoods.GaussianLikelihood().to(DT)
    likelihood.noise = torch.tensor(s2, dtype=DT)
    model = _ExactGP(_t(z_train), _t(y - ybar), likelihood, kernel).to(DT)
    model.eval()
    likelihood.eval()
    w = MEAN + rng.uniform(-2, 2, (50, 8)) * SCALE
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        expected = likelihood(model(_t((w - mean) / scale))).mean.numpy() + ybar
    np.testing.assert_allclose(reference_predict(spec, w), expected, rtol=0, atol=1e-9)


def test_clamp_is_applied_only_on_request():
    """Without ``apply_clamp`` the mean is unbounded; with it every sample is the mean
    clipped to the clamp (a fifth of them beyond it, both signs)."""
    spec0 = make_spec("linear_rbf", m=40, seed=8)
    w = in_domain_inputs(500, seed=9)
    y = reference_predict(spec0, w)
    clamp = float(np.quantile(np.abs(y), 0.8))
    spec = make_spec("linear_rbf", m=40, seed=8, clamp=clamp)
    np.testing.assert_array_equal(reference_predict(spec, w), y)
    yc = reference_predict(spec, w, apply_clamp=True)
    big = np.abs(y) > clamp
    assert 0.1 < big.mean() < 0.3 and (y > clamp).any() and (y < -clamp).any()
    np.testing.assert_array_equal(yc[~big], y[~big])
    np.testing.assert_array_equal(yc[big], np.sign(y[big]) * clamp)


def test_inputs_must_be_rows_of_eight():
    spec = make_spec("rbf", m=3)
    for bad in (np.zeros(8), np.zeros((4, 7))):
        with pytest.raises(NapasError, match=r"expects inputs of shape \(B, 8\)"):
            reference_predict(spec, bad)
    assert reference_predict(spec, np.zeros((0, 8))).shape == (0,)


# ---------------------------------------------------------------------- std
def test_std_with_the_sr_variance_matrix_is_the_sr_predictive_std():
    r"""With ``V = s^2 (K_ZX K_XZ + s^2 K_ZZ)^-1`` the oracle's std is the latent SR std,
    computed here as the exact-GP posterior variance of the degenerate kernel
    :math:`Q = K_{\cdot Z} K_{ZZ}^{-1} K_{Z \cdot}`, :math:`Q_{**} - Q_{*X}(Q_{XX} + s^2
    I)^{-1} Q_{X*}` (an N x N solve; R&W eq. 8.15 is the same in M x M form)."""
    rng = np.random.default_rng(10)
    n, m, s2 = 60, 12, 0.02
    spec0 = make_spec("linear_rbf_periodic", m=m, seed=11)
    z_train = rng.standard_normal((n, 8))
    kzz = stock_kernel(spec0, spec0.inducing, spec0.inducing)
    kzx = stock_kernel(spec0, spec0.inducing, z_train)
    V = s2 * np.linalg.inv(kzx @ kzx.T + s2 * kzz)
    spec = make_spec(
        "linear_rbf_periodic", m=m, seed=11, variance_matrix=0.5 * (V + V.T), std_threshold=1.0
    )
    w = in_domain_inputs(80, seed=12)
    z = (w - spec.input_mean) / spec.input_scale
    ksz = stock_kernel(spec, z, spec.inducing)
    kzz_inv = np.linalg.inv(kzz)
    q_sx = ksz @ kzz_inv @ kzx
    q_xx = kzx.T @ kzz_inv @ kzx
    q_ss = np.einsum("bm,mn,bn->b", ksz, kzz_inv, ksz)
    var = q_ss - np.einsum("bi,bi->b", q_sx, np.linalg.solve(q_xx + s2 * np.eye(n), q_sx.T).T)
    std = reference_std(spec, w)
    assert std.shape == (80,) and (std > 0).all()
    np.testing.assert_allclose(std, np.sqrt(var), rtol=1e-6)


def test_std_clips_negative_quadratic_forms_to_zero():
    """A negative-definite V (rounding, in practice) gives std 0, never NaN."""
    spec = make_spec("rbf", m=5, seed=13, variance_matrix=-np.eye(5), std_threshold=1.0)
    std = reference_std(spec, in_domain_inputs(10))
    assert np.array_equal(std, np.zeros(10))


def test_std_needs_a_variance_matrix():
    with pytest.raises(NapasError, match="no variance_matrix: predictive std is unavailable"):
        reference_std(make_spec("rbf", m=5), in_domain_inputs(2))


# ---------------------------------------------------------------------- domain
def test_out_of_domain_box_is_inclusive_and_non_finite_is_outside():
    """The box edges themselves are in the domain; a step beyond either edge in any one
    input, or any non-finite input, is out; no variance matrix: no std test."""
    spec = make_spec("rbf", m=5, seed=14)
    lo, hi = spec.domain_low, spec.domain_high
    rows, expected = [lo, hi, MEAN], [False, False, False]
    for v in range(8):
        for edge, sign in ((lo, -1.0), (hi, 1.0)):
            r = MEAN.copy()
            r[v] = edge[v] + sign * 1e-9 * SCALE[v]
            rows.append(r)
            expected.append(True)
    for bad in (np.nan, np.inf, -np.inf):
        r = MEAN.copy()
        r[5] = bad
        rows.append(r)
        expected.append(True)
    ood = reference_out_of_domain(spec, np.array(rows))
    assert ood.dtype == bool and ood.tolist() == expected


def test_out_of_domain_std_rule_row_by_row():
    """With a variance matrix a finite in-box sample is out exactly when its std (the
    quadratic form ``k V k`` evaluated row by row here) exceeds ``std_threshold``; rows
    outside the box or non-finite are out whatever their std."""
    rng = np.random.default_rng(15)
    a = rng.standard_normal((20, 20)) / 20
    spec0 = make_spec("linear_rbf", m=20, seed=15, variance_matrix=a @ a.T, std_threshold=1.0)
    w = in_domain_inputs(300, seed=16)
    std = np.array(
        [np.sqrt(max(k @ spec0.variance_matrix @ k, 0.0)) for k in reference_kernel(spec0, w)]
    )
    threshold = float(np.median(std))
    spec = make_spec("linear_rbf", m=20, seed=15, variance_matrix=a @ a.T, std_threshold=threshold)
    w[:10, 2] = spec.domain_high[2] + SCALE[2]  # outside the box
    w[10, 0] = np.nan
    ood = reference_out_of_domain(spec, w)
    assert ood[:11].all()
    np.testing.assert_array_equal(ood[11:], std[11:] > threshold)
    assert 0.3 < ood[11:].mean() < 0.7
