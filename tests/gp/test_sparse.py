"""Tests of the sparse predictors (napas_gpt.gp.sparse): SR algebra, SGPR, bad input.

Their export as predictor specs: ``tests/export/test_from_gp.py``; the sparse run:
``tests/gp/test_runner.py``."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.gp.sparse import (
    SparseGPR,
    SubsetOfRegressors,
    fit_sgpr,
    fit_sr_hyperparameters,
)
from napas_gpt.testing import max_rel_error as _rel

DT = torch.float64


# ---------------------------------------------------------------------- SR algebra
def test_sr_with_all_points_is_the_exact_posterior_mean(exact, val_data):
    # Z = X: (K^2 + s^2 K)^-1 K y = (K + s^2 I)^-1 y, the exact weights.
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z)
    w_val, _ = val_data
    assert _rel(sr.predict(w_val), exact.predict_mean(w_val)) < 1e-6
    assert _rel(sr.posterior_weights(), exact.posterior_weights()) < 1e-5


def test_sr_weights_and_variance_match_a_naive_solve(exact):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::20])
    kz = sr.kernel_matrix(sr.inducing_z)
    kzx = sr.kernel_matrix(sr.inducing_z, sr.train_z)
    s2 = sr.noise_variance().detach()
    normal = kzx @ kzx.mT + s2 * kz
    w_naive = torch.linalg.solve(normal, kzx @ sr.train_y_centered)
    assert _rel(sr.posterior_weights(), w_naive.detach()) < 1e-8
    V = sr.variance_matrix()
    assert _rel(V, (s2 * torch.linalg.inv(normal)).detach()) < 1e-8
    assert torch.equal(V, V.mT)


def test_sr_marginal_likelihood_matches_dense_gaussian(exact):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::10])
    kz = sr.kernel_matrix(sr.inducing_z)
    kzx = sr.kernel_matrix(sr.inducing_z, sr.train_z)
    n = sr.train_z.shape[0]
    Q = kzx.mT @ torch.linalg.solve(kz, kzx)
    cov = Q + sr.noise_variance() * torch.eye(n, dtype=DT)
    dense = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=DT), cov)
    expected = float(dense.log_prob(sr.train_y_centered).detach()) / n
    assert math.isclose(float(sr.marginal_log_likelihood().detach()), expected, rel_tol=1e-8)


def test_sr_hyperparameter_training_improves_evidence_and_leaves_exact_alone(exact):
    before = copy.deepcopy(exact.state_dict())
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::10])
    history = fit_sr_hyperparameters(sr, steps=15, lr=0.02)
    assert history[-1] < history[0]
    assert float(-sr.marginal_log_likelihood().detach()) < history[0]
    for k, v in exact.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_sr_std_warns_once(exact, val_data):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::10])
    w_val, _ = val_data
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, std = sr.predict(w_val[:5], return_std=True)
        sr.predict(w_val[:5], return_std=True)
    assert (
        sum(
            issubclass(c.category, UserWarning) and "overconfident" in str(c.message)
            for c in caught
        )
        == 1
    )
    assert np.all(std >= 0) and std.shape == (5,)


# ---------------------------------------------------------------------- SGPR
def test_sgpr_eval_mean_equals_its_sr_mean(exact, val_data):
    sgpr = SparseGPR.from_exact(exact, exact.train_z[::10])
    z0 = sgpr.inducing_z.detach().clone()
    history, seconds = fit_sgpr(sgpr, iters=15, lr=0.02)
    assert history[-1] < history[0] and seconds > 0
    assert not torch.equal(sgpr.inducing_z.detach(), z0)  # the locations were learned
    sr = sgpr.to_subset_of_regressors()
    assert torch.equal(sr.inducing_z, sgpr.inducing_z.detach())
    w_val, _ = val_data
    mean_gp = sgpr.predict_mean(w_val)
    mean_sr = sr.predict(w_val)
    assert _rel(mean_sr, mean_gp) < 1e-8
    post = sr.posterior_mean()
    assert np.array_equal(post.inducing, sgpr.inducing_z.detach().numpy())


# ---------------------------------------------------------------------- bad input
def test_bad_num_inducing_and_hyperparameters(exact):
    n = exact.train_z.shape[0]
    too_many = torch.cat([exact.train_z, exact.train_z[:1] + 0.1])
    with pytest.raises(
        NapasError, match=rf"num_inducing M={n + 1} exceeds the N={n} training points"
    ):
        SubsetOfRegressors.from_exact(exact, too_many)
    with pytest.raises(NapasError, match=rf"M={n + 1} exceeds"):
        SparseGPR.from_exact(exact, too_many)
    with pytest.raises(NapasError, match="must be >= 1"):
        SubsetOfRegressors.from_exact(exact, exact.train_z[:0])
    with pytest.raises(NapasError, match="M x 8"):
        SubsetOfRegressors.from_exact(exact, exact.train_z[:5, :3])
    broken = copy.deepcopy(exact)
    with torch.no_grad():
        broken.rbf.raw_outputscale.fill_(float("nan"))
    with pytest.raises(NapasError, match="not finite"):
        SubsetOfRegressors.from_exact(broken, exact.train_z[:5])
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[:5])
    with torch.no_grad():
        sr.likelihood.noise_covar.raw_noise.fill_(float("nan"))
    with pytest.raises(NapasError, match="not finite"):
        sr.posterior_weights()
