"""Tests of the eq. 9 kernels (napas_gpt.gp.kernels)."""

from __future__ import annotations

import math
import pickle
import unittest

import gpytorch
import pytest
import torch
from gpytorch.test.base_kernel_test_case import BaseKernelTestCase

from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import (
    KERNEL_NAMES,
    OffsetLinearKernel,
    RBFPeriodicKernel,
    build_kernel,
    count_hyperparameters,
)

DT = torch.float64


# --- gpytorch's own kernel test suite ---------------------------------------------------
class TestRBFPeriodicKernelGpytorch(BaseKernelTestCase, unittest.TestCase):
    seed = 0

    def create_kernel_no_ard(self, **kwargs):
        return RBFPeriodicKernel(**kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        return RBFPeriodicKernel(ard_num_dims=num_dims, **kwargs)


class TestRBFKernelNonPeriodicGpytorch(BaseKernelTestCase, unittest.TestCase):
    seed = 1

    def create_kernel_no_ard(self, **kwargs):
        return RBFPeriodicKernel(periodic=False, **kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        return RBFPeriodicKernel(ard_num_dims=num_dims, periodic=False, **kwargs)


class TestOffsetLinearKernelGpytorch(BaseKernelTestCase, unittest.TestCase):
    seed = 2

    def create_kernel_no_ard(self, **kwargs):
        # num_dims=1: one variance and offset shared by (broadcast over) all dimensions.
        kernel = OffsetLinearKernel(1, **kwargs)
        kernel.offset = 0.3  # non-zero so the offset path is exercised
        return kernel

    def create_kernel_ard(self, num_dims, **kwargs):
        kernel = OffsetLinearKernel(num_dims, **kwargs)
        kernel.offset = torch.linspace(-0.5, 0.5, num_dims)
        return kernel


# --- helpers ------------------------------------------------------------------------------
def _naive_eq9(w1, w2, ls, outputscale, period, lam_sin, var, offset, s=None, lin_dims=(0, 1)):
    """Eq. 9 written out term by term with a D x N x M difference tensor (reference only)."""
    s = torch.ones(w1.shape[-1], dtype=w1.dtype) if s is None else s
    d = w1[:, None, :] - w2[None, :, :]  # N x M x D
    rbf = (d**2 / (2.0 * ls**2)).sum(-1)
    k = outputscale * torch.exp(-rbf)
    if period is not None:
        per = (torch.sin(math.pi * d * s / period) ** 2).sum(-1) / (2.0 * lam_sin**2)
        k = outputscale * torch.exp(-rbf - per)
    if var is not None:
        u1 = w1[:, list(lin_dims)] - offset
        u2 = w2[:, list(lin_dims)] - offset
        k = k + (var * u1[:, None, :] * u2[None, :, :]).sum(-1)
    return k


def _random_hypers(gen, num_dims=8):
    return {
        "ls": 0.5 + torch.rand(num_dims, generator=gen, dtype=DT),
        "outputscale": 0.7,
        "period": 0.37,
        "lam_sin": 0.8,
        "var": torch.tensor([0.4, 1.3], dtype=DT),
        "offset": torch.tensor([0.2, -0.1], dtype=DT),
    }


def _set(kernel, h, s=None):
    lin, rbf = kernel.kernels
    lin.variance = h["var"]
    lin.offset = h["offset"]
    rbf.lengthscale = h["ls"]
    rbf.outputscale = h["outputscale"]
    if rbf.periodic:
        rbf.period_length = h["period"]
        rbf.periodic_lengthscale = h["lam_sin"]
    if s is not None:
        rbf.set_input_scale(s)


# --- equality with eq. 9 ------------------------------------------------------------------
@pytest.mark.parametrize("use_scale", [False, True])
def test_full_kernel_matches_naive_eq9(use_scale):
    gen = torch.Generator().manual_seed(3)
    w1 = torch.randn(37, 8, generator=gen, dtype=DT)
    w2 = torch.randn(23, 8, generator=gen, dtype=DT) + 0.5
    s = (0.1 + torch.rand(8, generator=gen, dtype=DT) * 3.0) if use_scale else None
    h = _random_hypers(gen)
    kernel = build_kernel("linear_rbf_periodic")
    _set(kernel, h, s)
    with torch.no_grad():
        got = kernel(w1, w2).to_dense()
        got_sym = kernel(w1).to_dense()
        got_diag = kernel(w1, diag=True)
    want = _naive_eq9(w1, w2, h["ls"], 0.7, 0.37, 0.8, h["var"], h["offset"], s)
    want_sym = _naive_eq9(w1, w1, h["ls"], 0.7, 0.37, 0.8, h["var"], h["offset"], s)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(got_sym, want_sym, rtol=0, atol=1e-12)
    torch.testing.assert_close(got_diag, want_sym.diagonal(), rtol=0, atol=1e-12)


def test_non_periodic_is_ard_rbf():
    gen = torch.Generator().manual_seed(4)
    x1 = torch.randn(30, 8, generator=gen, dtype=DT)
    x2 = torch.randn(20, 8, generator=gen, dtype=DT)
    ls = 0.5 + torch.rand(8, generator=gen, dtype=DT)
    ours = RBFPeriodicKernel(ard_num_dims=8, periodic=False).to(DT)
    ours.lengthscale, ours.outputscale = ls, 1.7
    ref = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=8)).to(DT)
    # a tensor: gpytorch's setter would round a Python float through float32
    ref.base_kernel.lengthscale, ref.outputscale = ls, torch.tensor(1.7, dtype=DT)
    with torch.no_grad():
        got = ours(x1, x2).to_dense()
        torch.testing.assert_close(got, ref(x1, x2).to_dense(), rtol=0, atol=1e-12)
        want = 1.7 * torch.exp(-(((x1[:, None] - x2[None]) / ls) ** 2).sum(-1) / 2)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    assert not hasattr(ours, "raw_period_length")
    assert not hasattr(ours, "raw_periodic_lengthscale")
    assert count_hyperparameters(ours) == 9


def test_input_scale_makes_period_physical():
    """Period in metres: (z, input_scale=s, lambda) == (w, input_scale=1, lambda*s)."""
    gen = torch.Generator().manual_seed(5)
    mean = torch.rand(8, generator=gen, dtype=DT)
    scale = torch.tensor([0.03, 0.02, 1e-5, 2e-5, 5e-6, 1e-5, 3e-5, 1e-5], dtype=DT)
    w = mean + scale * torch.randn(40, 8, generator=gen, dtype=DT)
    z = (w - mean) / scale
    ls_z = 0.5 + torch.rand(8, generator=gen, dtype=DT)

    on_z = RBFPeriodicKernel(ard_num_dims=8).to(DT)
    on_w = RBFPeriodicKernel(ard_num_dims=8).to(DT)
    for k, ls in ((on_z, ls_z), (on_w, ls_z * scale)):
        k.lengthscale, k.outputscale = ls, 1.3
        k.period_length, k.periodic_lengthscale = 0.025, 0.6
    on_z.set_input_scale(scale)
    assert on_z.input_scale.shape == (1, 8)
    with torch.no_grad():
        torch.testing.assert_close(on_z(z).to_dense(), on_w(w).to_dense(), rtol=0, atol=1e-12)
        # the periodic term alone (RBF switched off by huge lengthscales) is the physical one
        on_z.lengthscale = 1e12
        per = torch.sin(math.pi * (w[:, None] - w[None]) / 0.025).pow(2).sum(-1) / (2 * 0.36)
        torch.testing.assert_close(on_z(z).to_dense(), 1.3 * torch.exp(-per), rtol=0, atol=1e-12)


def test_set_input_scale_validation():
    k = RBFPeriodicKernel(ard_num_dims=3)
    with pytest.raises(ValueError):
        k.set_input_scale(torch.tensor([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError):
        k.set_input_scale(torch.ones(4))
    k.set_input_scale(2.0)
    assert torch.equal(k.input_scale, torch.full((1, 3), 2.0))
    shared = RBFPeriodicKernel()  # no ARD: the buffer grows to D
    shared.set_input_scale(torch.tensor([1.0, 2.0]))
    assert shared.input_scale.shape == (1, 2)
    assert "input_scale" in shared.state_dict()


def test_offset_linear_matches_formula():
    gen = torch.Generator().manual_seed(6)
    x1 = torch.randn(11, 5, generator=gen, dtype=DT)
    x2 = torch.randn(7, 5, generator=gen, dtype=DT)
    k = OffsetLinearKernel(2, active_dims=(0, 1)).to(DT)
    k.variance = torch.tensor([0.5, 2.0], dtype=DT)
    k.offset = torch.tensor([0.3, -0.2], dtype=DT)
    want = 0.5 * (x1[:, None, 0] - 0.3) * (x2[None, :, 0] - 0.3) + 2.0 * (x1[:, None, 1] + 0.2) * (
        x2[None, :, 1] + 0.2
    )
    with torch.no_grad():
        torch.testing.assert_close(k(x1, x2).to_dense(), want, rtol=0, atol=1e-12)
        torch.testing.assert_close(
            k(x1, diag=True), k(x1).to_dense().diagonal(), atol=1e-12, rtol=0
        )
    with pytest.raises(RuntimeError):
        OffsetLinearKernel(2)(x1).to_dense()


def test_gradcheck_inputs_and_hyperparameters():
    kernel = build_kernel("linear_rbf_periodic", num_dims=3)
    gen = torch.Generator().manual_seed(7)
    _set(kernel, _random_hypers(gen, 3), torch.tensor([0.5, 2.0, 1.0], dtype=DT))
    params = dict(kernel.named_parameters())
    names = list(params)

    def f(x1, x2, *values):
        out = torch.func.functional_call(kernel, dict(zip(names, values)), (x1, x2))
        return out.to_dense()

    x1 = torch.randn(5, 3, generator=gen, dtype=DT, requires_grad=True)
    x2 = torch.randn(4, 3, generator=gen, dtype=DT, requires_grad=True)
    values = [p.detach().clone().requires_grad_(True) for p in params.values()]
    assert torch.autograd.gradcheck(f, (x1, x2, *values))


def test_kernel_with_priors_pickles():
    prior = gpytorch.priors.GammaPrior(2.0, 1.0)
    k = RBFPeriodicKernel(
        ard_num_dims=2,
        outputscale_prior=prior,
        period_length_prior=prior,
        periodic_lengthscale_prior=prior,
        lengthscale_prior=prior,
    )
    lin = OffsetLinearKernel(
        2, variance_prior=prior, offset_prior=gpytorch.priors.NormalPrior(0, 1)
    )
    for kern in (k, lin):
        clone = pickle.loads(pickle.dumps(kern))
        assert len(list(clone.named_priors())) == len(list(kern.named_priors()))


def test_periodic_options_rejected_without_periodic():
    with pytest.raises(ValueError):
        RBFPeriodicKernel(periodic=False, period_length_constraint=gpytorch.constraints.Positive())


# --- structures and hyperparameter counts ---------------------------------------------
@pytest.mark.parametrize(
    ("name", "count"), [("rbf", 10), ("linear_rbf", 14), ("linear_rbf_periodic", 16)]
)
def test_hyperparameter_counts_match_paper(name, count):
    kernel = build_kernel(name)
    likelihood = gpytorch.likelihoods.GaussianLikelihood()
    assert count_hyperparameters(kernel) + count_hyperparameters(likelihood) == count
    assert all(p.dtype == DT for p in kernel.parameters())


def test_kernel_names_and_unknown_name():
    assert KERNEL_NAMES == ("rbf", "linear_rbf", "linear_rbf_periodic")
    with pytest.raises(NapasError, match="valid kernels: rbf, linear_rbf, linear_rbf_periodic"):
        build_kernel("matern")


def test_batch_hyperparameter_shapes():
    k = RBFPeriodicKernel(ard_num_dims=3, batch_shape=torch.Size([2]))
    assert k.lengthscale.shape == (2, 1, 3)
    assert k.outputscale.shape == (2,)
    assert k.period_length.shape == (2, 1, 1)
    assert k.periodic_lengthscale.shape == (2, 1, 1)
    assert k.input_scale.shape == (2, 1, 3)
    lin = OffsetLinearKernel(2, batch_shape=torch.Size([2]))
    assert lin.variance.shape == (2, 1, 2) and lin.offset.shape == (2, 1, 2)
