"""Tests of the fast exact marginal log likelihood (napas_gpt.gp.mll)."""

from __future__ import annotations

import math
import warnings

import gpytorch
import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.gp.mll import NumericalWarning, cholesky_with_jitter, exact_mll

DT = torch.float64


def _problem(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=gen, dtype=DT)
    K = torch.exp(-0.5 * torch.cdist(x, x).pow(2) / 0.3**2) * 1.5 + 0.05 * torch.eye(n, dtype=DT)
    y = torch.randn(n, generator=gen, dtype=DT)
    return K, y


def test_value_matches_multivariate_normal():
    K, y = _problem(60)
    got = exact_mll(K, y)
    mvn = gpytorch.distributions.MultivariateNormal(torch.zeros(60, dtype=DT), K)
    with gpytorch.settings.max_cholesky_size(10**6):
        want = mvn.log_prob(y) / 60
    direct = (
        -0.5 * y @ torch.linalg.solve(K, y) - 0.5 * torch.logdet(K) - 30 * math.log(2 * math.pi)
    ) / 60
    assert abs(got.item() - want.item()) < 1e-10
    assert abs(got.item() - direct.item()) < 1e-10


def test_gradient_matches_autograd_through_cholesky():
    K, y = _problem(40, seed=1)
    K1, y1 = K.clone().requires_grad_(True), y.clone().requires_grad_(True)
    gK, gy = torch.autograd.grad(exact_mll(K1, y1), (K1, y1))
    K2, y2 = K.clone().requires_grad_(True), y.clone().requires_grad_(True)
    ref = torch.distributions.MultivariateNormal(torch.zeros(40, dtype=DT), K2).log_prob(y2) / 40
    rK, ry = torch.autograd.grad(ref, (K2, y2))
    torch.testing.assert_close(gy, ry, rtol=1e-9, atol=1e-12)
    # torch's cholesky backward only sees one triangle; compare the symmetric parts.
    torch.testing.assert_close(gK, 0.5 * (rK + rK.mT), rtol=1e-9, atol=1e-12)
    assert torch.equal(gK, gK.mT)  # exactly symmetric


def test_gradcheck_small_problem():
    gen = torch.Generator().manual_seed(2)
    A = torch.randn(6, 6, generator=gen, dtype=DT, requires_grad=True)
    y = torch.randn(6, generator=gen, dtype=DT, requires_grad=True)

    def f(A, y):
        # Symmetric PD parametrisation: the gradient w.r.t. K is the symmetric one.
        K = A @ A.mT + 0.5 * (A + A.mT) + 7.0 * torch.eye(6, dtype=DT)
        return exact_mll(K, y)

    assert torch.autograd.gradcheck(f, (A, y))


def test_no_warning_when_positive_definite():
    K, _ = _problem(20)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        L, jitter = cholesky_with_jitter(K)
    assert jitter == 0.0
    torch.testing.assert_close(L @ L.mT, K, rtol=0, atol=1e-13)


def test_singular_covariance_gets_jitter_and_warns():
    gen = torch.Generator().manual_seed(3)
    B = torch.randn(12, 2, generator=gen, dtype=DT)
    K = B @ B.mT  # rank 2
    y = torch.randn(12, generator=gen, dtype=DT)
    with pytest.warns(NumericalWarning, match="jitter"):
        L, jitter = cholesky_with_jitter(K)
    assert jitter > 0.0
    torch.testing.assert_close(L @ L.mT, K + jitter * torch.eye(12, dtype=DT), rtol=0, atol=1e-12)
    Kg = K.clone().requires_grad_(True)
    with pytest.warns(NumericalWarning):
        value = exact_mll(Kg, y)
    assert torch.isfinite(value)
    value.backward()
    assert torch.isfinite(Kg.grad).all()


@pytest.mark.parametrize("bad", ["negative_diagonal", "nan"])
def test_hopeless_covariance_raises(bad):
    K, y = _problem(8)
    if bad == "negative_diagonal":
        K = -K
    else:
        K = K.clone()
        K[2, 3] = K[3, 2] = float("nan")
    with pytest.raises(NapasError, match="not positive definite even with jitter"):
        exact_mll(K, y)


def test_shape_checks():
    K, y = _problem(5)
    with pytest.raises(ValueError):
        exact_mll(K, y[:4])
    with pytest.raises(ValueError):
        exact_mll(K[None], y)
    with pytest.raises(ValueError):
        cholesky_with_jitter(torch.ones(3, 4, dtype=DT))


def test_noise_argument_equals_explicit_diagonal():
    K, y = _problem(30, seed=4)
    noise = torch.tensor(0.3, dtype=DT, requires_grad=True)
    K1 = K.clone().requires_grad_(True)
    v1 = exact_mll(K1, y, noise)
    g1 = torch.autograd.grad(v1, (K1, noise))
    K2 = K.clone().requires_grad_(True)
    noise2 = noise.detach().clone().requires_grad_(True)
    v2 = exact_mll(K2 + noise2 * torch.eye(30, dtype=DT), y)
    g2 = torch.autograd.grad(v2, (K2, noise2))
    assert abs(v1.item() - v2.item()) < 1e-14
    torch.testing.assert_close(g1[0], g2[0], rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(g1[1], g2[1], rtol=1e-12, atol=1e-15)
    assert exact_mll(K, y, 0.3).item() == pytest.approx(v1.item(), abs=1e-15)
    with pytest.raises(ValueError):
        exact_mll(K, y, torch.ones(2, dtype=DT))


def test_gradcheck_with_noise():
    gen = torch.Generator().manual_seed(5)
    A = torch.randn(5, 5, generator=gen, dtype=DT, requires_grad=True)
    y = torch.randn(5, generator=gen, dtype=DT, requires_grad=True)
    noise = torch.tensor([0.7], dtype=DT, requires_grad=True)

    def f(A, y, noise):
        return exact_mll(A @ A.mT + 0.1 * torch.eye(5, dtype=DT), y, noise)

    assert torch.autograd.gradcheck(f, (A, y, noise))
