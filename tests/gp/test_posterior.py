"""Tests of napas_gpt.gp.posterior: the GP posterior mean handed over as plain arrays.

The fields of :class:`PosteriorMean` must be the posterior mean of the module docstring:
evaluated here in float64 numpy, in physical units (eq. 9 on ``w``, not the kernel's
standardised coordinates), they give what the gpytorch kernel they were read from gives,
and for a subset-of-regressors model the SR mean and variance of Rasmussen & Williams
(2006, Section 8.3.1) computed from the raw data. The exported spec built from these
fields: ``tests/export/test_from_gp.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import KERNEL_NAMES, OffsetLinearKernel, build_kernel, kernel_parts
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.posterior import PosteriorMean, kernel_hyperparameters, posterior_mean
from napas_gpt.gp.sparse import SubsetOfRegressors

# Small dense ops: intra-op threads only add contention on a shared machine.
pytestmark = pytest.mark.usefixtures("single_thread")

DT = torch.float64
SCALE = np.array([0.026, 0.026, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
MEAN = np.array([0.012, -0.021, 1e-4, -2e-4, 1.5e-3, 1e-5, -1e-5, 2e-5])
PITCH = 0.027


def configure(kernel, *, seed: int = 0, scale: np.ndarray = SCALE):
    """Non-default hyperparameters on a :func:`build_kernel` kernel (returned parts)."""
    rng = np.random.default_rng(seed)
    rbf, lin = kernel_parts(kernel)
    rbf.lengthscale = torch.as_tensor(rng.uniform(0.3, 2.0, (1, 8)), dtype=DT)
    rbf.outputscale = 1.9
    if rbf.periodic:
        rbf.set_input_scale(torch.as_tensor(scale, dtype=DT))
        rbf.period_length = PITCH
        rbf.periodic_lengthscale = 0.8
    if lin is not None:
        lin.variance = torch.as_tensor(rng.uniform(0.2, 0.7, lin.variance.shape), dtype=DT)
        with torch.no_grad():
            lin.offset.copy_(torch.as_tensor(rng.normal(0, 0.3, lin.offset.shape)))
    return rbf, lin


def eq9(post: PosteriorMean, w1: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """``k(w1, w2)`` (B1, B2) from the plain fields, in physical units: RBF lengthscales
    ``lambda * s``, the sine term on ``w - w'`` with the period in metres, the linear term
    on the standardised inputs of ``post.linear_dims``."""
    d = w1[:, None, :] - w2[None, :, :]
    expo = -0.5 * np.sum((d / post.rbf_lengthscale_physical) ** 2, -1)
    if post.period is not None:
        expo -= np.sum(np.sin(np.pi * d / post.period) ** 2, -1) / (
            2 * post.periodic_lengthscale**2
        )
    k = post.outputscale * np.exp(expo)
    z1 = (w1 - post.input_mean) / post.input_scale
    z2 = (w2 - post.input_mean) / post.input_scale
    for i, v in enumerate(post.linear_dims):
        c = post.linear_offset[i]
        k = k + post.linear_variance[i] * np.outer(z1[:, v] - c, z2[:, v] - c)
    return k


def mean_from_fields(post: PosteriorMean, w: np.ndarray) -> np.ndarray:
    """``ybar + k(w, W_Z) weights`` with the inducing points mapped back to physical units."""
    w_inducing = post.input_mean + post.inducing * post.input_scale
    return post.output_mean + eq9(post, w, w_inducing) @ post.weights


def physical(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return MEAN + rng.uniform(-2.0, 2.0, (n, 8)) * SCALE


def hand_over(kernel, **kw) -> tuple[PosteriorMean, torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(1)
    z = torch.as_tensor(rng.standard_normal((15, 8)), dtype=DT)
    weights = torch.as_tensor(rng.standard_normal(15), dtype=DT)
    post = posterior_mean(
        kernel,
        kw.pop("name", "linear_rbf_periodic"),
        z,
        weights,
        input_mean=torch.as_tensor(MEAN, dtype=DT),
        input_scale=torch.as_tensor(SCALE, dtype=DT),
        output_mean=torch.tensor(0.4, dtype=DT),
        hyperparameters={"note": "h"},
        **kw,
    )
    return post, z, weights


# ---------------------------------------------------------------------- the fields
def assert_mean_matches_kernel(post, kernel, z_inducing, weights, w):
    """numpy eq. 9 from ``post``'s fields at physical inputs ``w`` equals
    ``0.4 + kernel(z, Z) @ weights`` (the output mean 0.4 of :func:`hand_over`)."""
    z = (torch.as_tensor(w) - torch.as_tensor(MEAN)) / torch.as_tensor(SCALE)
    with torch.no_grad():
        expected = 0.4 + kernel(z, z_inducing).to_dense() @ weights
    np.testing.assert_allclose(mean_from_fields(post, w), expected.numpy(), rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("name", KERNEL_NAMES)
def test_fields_give_the_kernels_posterior_mean(name):
    """numpy eq. 9 from the fields == ``output_mean + kernel(z, Z) @ weights`` evaluated by
    the gpytorch kernel the fields were read from, for every structure."""
    kernel = build_kernel(name)
    configure(kernel, seed=2)
    post, z_inducing, weights = hand_over(kernel, name=name)
    assert post.kernel == name and post.n_inducing == 15
    assert (post.period is None) == (name != "linear_rbf_periodic")
    assert post.linear_dims == ((0, 1) if name != "rbf" else ())
    assert_mean_matches_kernel(post, kernel, z_inducing, weights, physical(40, seed=3))


def test_linear_term_on_other_dims():
    """The linear dims are read from the kernel, not assumed to be x and y."""
    kernel = build_kernel("linear_rbf", linear_dims=(2, 5))
    configure(kernel, seed=4)
    post, z_inducing, weights = hand_over(kernel, name="linear_rbf")
    assert post.linear_dims == (2, 5) and post.linear_variance.shape == (2,)
    assert_mean_matches_kernel(post, kernel, z_inducing, weights, physical(30, seed=5))


def test_a_shared_linear_variance_and_offset_are_expanded_per_dim():
    """``OffsetLinearKernel(num_dims=1)`` on x and y: one variance and one offset, written
    out once per linear dim (and the mean still matches the kernel)."""
    lin = OffsetLinearKernel(1, active_dims=(0, 1)).to(DT)
    kernel = lin + build_kernel("rbf")
    configure(kernel, seed=6)
    lin.variance = torch.tensor([[0.45]], dtype=DT)
    with torch.no_grad():
        lin.offset.fill_(-0.3)
    post, z_inducing, weights = hand_over(kernel, name="linear_rbf")
    np.testing.assert_array_equal(post.linear_variance, [0.45, 0.45])
    np.testing.assert_array_equal(post.linear_offset, [-0.3, -0.3])
    w = physical(20, seed=7)
    z = (torch.as_tensor(w) - torch.as_tensor(MEAN)) / torch.as_tensor(SCALE)
    with torch.no_grad():
        expected = 0.4 + kernel(z, z_inducing).to_dense() @ weights
    np.testing.assert_allclose(mean_from_fields(post, w), expected.numpy(), rtol=1e-11, atol=1e-12)


def test_fields_are_float64_numpy_copies():
    """float32 tensors in, float64 numpy out; no field shares memory with the model, and
    the hyperparameter dict is a copy."""
    kernel = build_kernel("linear_rbf_periodic")
    rbf, _ = configure(kernel, seed=8)
    z = torch.randn(6, 8, generator=torch.Generator().manual_seed(0))
    weights = torch.arange(6, dtype=torch.float32)
    variance = torch.eye(6, dtype=torch.float32)
    hyper = {"noise": 0.1}
    post = posterior_mean(
        kernel, "linear_rbf_periodic", z, weights,
        input_mean=torch.as_tensor(MEAN, dtype=torch.float32),
        input_scale=torch.as_tensor(SCALE, dtype=DT),
        output_mean=torch.tensor(1.5), hyperparameters=hyper, variance_matrix=variance,
    )  # fmt: skip
    arrays = ("input_mean", "input_scale", "inducing", "weights", "rbf_lengthscale")
    arrays += ("linear_variance", "linear_offset", "variance_matrix")
    for name in arrays:
        value = getattr(post, name)
        assert isinstance(value, np.ndarray) and value.dtype == np.float64, name
    for name in ("outputscale", "output_mean", "period", "periodic_lengthscale"):
        assert type(getattr(post, name)) is float, name
    before = post.rbf_lengthscale.copy()
    z.add_(1.0)
    weights.add_(1.0)
    variance.mul_(3.0)
    rbf.lengthscale = torch.full((1, 8), 9.0, dtype=DT)
    hyper["noise"] = 7.0
    assert post.inducing[0, 0] != z[0, 0].item() and post.weights.tolist() == list(range(6))
    np.testing.assert_array_equal(post.variance_matrix, np.eye(6))
    np.testing.assert_array_equal(post.rbf_lengthscale, before)
    assert post.hyperparameters == {"noise": 0.1}
    np.testing.assert_array_equal(post.input_mean, MEAN.astype(np.float32))
    assert post.output_mean == 1.5


def test_variance_matrix_is_optional():
    post, _, _ = hand_over(build_kernel("rbf"), name="rbf")
    assert post.variance_matrix is None and post.period is None and post.linear_variance is None


def test_physical_lengthscale_is_standardised_times_scale():
    kernel = build_kernel("rbf")
    rbf, _ = configure(kernel, seed=9)
    post, _, _ = hand_over(kernel, name="rbf")
    lam = rbf.lengthscale.detach().reshape(-1).numpy()
    np.testing.assert_allclose(post.rbf_lengthscale_physical, lam * SCALE, rtol=1e-15)
    np.testing.assert_allclose(post.rbf_lengthscale, lam, rtol=1e-15)


def test_periodic_input_scale_must_be_the_standardisation():
    """The sine term is only eq. 9 in these coordinates when the kernel's input scale is
    the model's; a kernel without the sine term has no such constraint."""
    kernel = build_kernel("linear_rbf_periodic")
    configure(kernel, seed=10, scale=SCALE * (1 + 1e-9))
    with pytest.raises(NapasError, match="kernel input_scale differs"):
        hand_over(kernel)
    plain = build_kernel("linear_rbf")
    configure(plain, seed=10)
    kernel_parts(plain)[0].set_input_scale(torch.as_tensor(2 * SCALE, dtype=DT))
    assert hand_over(plain, name="linear_rbf")[0].period is None


# ---------------------------------------------------------------------- hyperparameters
@pytest.mark.parametrize("name", KERNEL_NAMES)
def test_kernel_hyperparameters_layout_and_values(name):
    kernel = build_kernel(name)
    rbf, lin = configure(kernel, seed=11)
    hyper = kernel_hyperparameters(rbf, lin, torch.tensor(0.0123, dtype=DT), torch.tensor(SCALE))
    keys = {"noise_variance_N2", "outputscale_N2"}
    keys |= {"rbf_lengthscale_standardized", "rbf_lengthscale_physical"}
    if name == "linear_rbf_periodic":
        keys |= {"period_m", "periodic_lengthscale"}
    if name != "rbf":
        keys |= {"linear_variance_standardized", "linear_offset_standardized"}
    assert set(hyper) == keys
    lam = rbf.lengthscale.detach().reshape(-1).numpy()
    assert hyper["noise_variance_N2"] == pytest.approx(0.0123, rel=1e-15)
    assert hyper["outputscale_N2"] == pytest.approx(1.9, rel=1e-14)
    np.testing.assert_allclose(hyper["rbf_lengthscale_standardized"], lam, rtol=1e-15)
    np.testing.assert_allclose(hyper["rbf_lengthscale_physical"], lam * SCALE, rtol=1e-15)
    if name == "linear_rbf_periodic":
        assert hyper["period_m"] == pytest.approx(PITCH, rel=1e-14)
        assert hyper["periodic_lengthscale"] == pytest.approx(0.8, rel=1e-14)
    if lin is not None:
        assert hyper["linear_variance_standardized"] == lin.variance.detach().reshape(-1).tolist()
        assert hyper["linear_offset_standardized"] == lin.offset.detach().reshape(-1).tolist()
    for value in hyper.values():
        assert isinstance(value, (float, list))


# ---------------------------------------------------------------------- SR end to end
def test_sr_fields_carry_the_sr_posterior():
    r"""An SR model's fields (``include_variance``) give, in numpy from the raw data, the
    SR mean :math:`\bar y + K_{*Z}(K_{ZX}K_{XZ} + s^2 K_{ZZ})^{-1} K_{ZX}(\mathbf y -
    \bar y)` and latent variance :math:`s^2 K_{*Z}(K_{ZX}K_{XZ} + s^2 K_{ZZ})^{-1}K_{Z*}`
    (R&W eqs. 8.14, 8.15), the kernel being eq. 9 in physical units."""
    w = physical(50, seed=12)
    y = np.sin(2 * np.pi * w[:, 0] / PITCH) + 1e4 * w[:, 4] + 0.05
    gp = DisturbanceGP(w, y, "linear_rbf_periodic")
    configure(gp.covar_module, seed=13, scale=gp.input_scale.numpy())
    gp.likelihood.noise = torch.tensor(0.03, dtype=DT)
    sr = SubsetOfRegressors.from_exact(gp, gp.train_z[::5])
    post = sr.posterior_mean(include_variance=True)
    assert post.variance_matrix.shape == (10, 10)
    w_z = post.input_mean + post.inducing * post.input_scale
    kzz, kzx = eq9(post, w_z, w_z), eq9(post, w_z, w)
    normal = kzx @ kzx.T + 0.03 * kzz
    w_test = physical(25, seed=14)
    ksz = eq9(post, w_test, w_z)
    mean = y.mean() + ksz @ np.linalg.solve(normal, kzx @ (y - y.mean()))
    var = 0.03 * np.einsum("bm,bm->b", ksz, np.linalg.solve(normal, ksz.T).T)
    np.testing.assert_allclose(mean_from_fields(post, w_test), mean, rtol=0, atol=1e-8)
    k = eq9(post, w_test, w_z)
    var_fields = np.einsum("bm,mn,bn->b", k, post.variance_matrix, k)
    np.testing.assert_allclose(var_fields, var, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(post.input_mean, w.mean(0), rtol=1e-12)
    assert post.output_mean == pytest.approx(y.mean(), rel=1e-14)
    assert post.hyperparameters["noise_variance_N2"] == pytest.approx(0.03, rel=1e-12)


def test_exact_model_fields_carry_the_exact_posterior_mean():
    """An exact model's fields give ``ybar + k(w, X) (K + s^2 I)^-1 (y - ybar)`` computed
    in numpy from the raw data."""
    w = physical(40, seed=15)
    y = np.cos(2 * np.pi * w[:, 1] / PITCH) - 2e4 * w[:, 3]
    gp = DisturbanceGP(w, y, "linear_rbf_periodic")
    configure(gp.covar_module, seed=16, scale=gp.input_scale.numpy())
    gp.likelihood.noise = torch.tensor(0.02, dtype=DT)
    post = gp.posterior_mean()
    K = eq9(post, w, w) + 0.02 * np.eye(40)
    w_test = physical(30, seed=17)
    expected = y.mean() + eq9(post, w_test, w) @ np.linalg.solve(K, y - y.mean())
    np.testing.assert_allclose(mean_from_fields(post, w_test), expected, rtol=0, atol=1e-8)
