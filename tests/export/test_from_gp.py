"""Tests of napas_gpt.export.from_gp: trained GP models -> predictor specs.

The exact-model path (spec_from_exact, untrained models refused) is tested with the run
dirs in ``test_pipeline.py``; here the sparse path and the plain-array hand-over
(napas_gpt.gp.posterior) on a small twin fit.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.export import GPMeanPredictor, reference_predict, reference_std
from napas_gpt.export.from_gp import spec_from_exact, spec_from_posterior
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.sparse import SparseGPR, SubsetOfRegressors, fit_sgpr
from napas_gpt.testing import max_rel_error as _rel


def test_spec_parity_with_reference_predict(exact, data, val_data):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::6])
    ds, split = data
    w_tr = ds.w[split.train]
    spec = spec_from_posterior(
        sr.posterior_mean(include_variance=True),
        domain_low=w_tr.min(0),
        domain_high=w_tr.max(0),
        clamp=100.0,
        metadata={"dataset_sha256": ds.sha256()},
        std_threshold=1.0,
    )
    w_val, _ = val_data
    assert _rel(reference_predict(spec, w_val), sr.predict(w_val)) < 1e-10
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, std = sr.predict(w_val, return_std=True)
    assert np.allclose(reference_std(spec, w_val), std, rtol=1e-8, atol=1e-10)
    assert spec.metadata["model"] == "sr" and spec.n_inducing == sr.num_inducing
    assert spec.metadata["dataset_sha256"] == ds.sha256()
    assert spec.metadata["hyperparameters"]["period_m"] == pytest.approx(
        float(exact.rbf.period_length.detach())
    )
    with pytest.raises(NapasError, match="std_threshold"):
        spec_from_posterior(
            sr.posterior_mean(include_variance=True),
            domain_low=w_tr.min(0),
            domain_high=w_tr.max(0),
            clamp=1.0,
        )


@pytest.mark.parametrize("kernel", ["rbf", "linear_rbf", "linear_rbf_periodic"])
def test_exported_mean_matches_sr_predict(exact, data, kernel, val_data):
    """Every kernel: the spec's oracle and the exported eager module are the SR mean."""
    ds, split = data
    if kernel == exact.kernel_name:
        model = exact
    else:
        model = DisturbanceGP(ds.w[split.train], ds.y[split.train], kernel)
        model.initialize_from_physics(pitch=0.027)
    sr = SubsetOfRegressors.from_exact(model, model.train_z[::7])
    w_val, _ = val_data
    spec = spec_from_posterior(
        sr.posterior_mean(), domain_low=ds.w.min(0), domain_high=ds.w.max(0), clamp=100.0
    )
    assert spec.kernel == kernel
    with torch.no_grad():
        fast = GPMeanPredictor(spec)(torch.as_tensor(w_val))
    assert fast.dtype == torch.float64
    assert _rel(fast.numpy(), sr.predict(w_val)) < 1e-10
    assert _rel(reference_predict(spec, w_val), fast.numpy()) < 1e-10


def test_sgpr_eval_mean_equals_exported_sr_mean(exact, data, val_data):
    sgpr = SparseGPR.from_exact(exact, exact.train_z[::10])
    fit_sgpr(sgpr, iters=15, lr=0.02)
    ds, _ = data
    w_val, _ = val_data
    spec = spec_from_posterior(
        sgpr.to_subset_of_regressors().posterior_mean(),
        domain_low=ds.w.min(0),
        domain_high=ds.w.max(0),
        clamp=100.0,
    )
    assert _rel(reference_predict(spec, w_val), sgpr.predict_mean(w_val)) < 1e-8


def test_exact_posterior_mean_is_alpha_on_the_training_inputs(exact, val_data):
    post = exact.posterior_mean()
    assert np.array_equal(post.inducing, exact.train_z.numpy())
    assert np.array_equal(post.weights, exact.posterior_weights().numpy())
    assert post.linear_dims == (0, 1) and post.period is not None
    spec = spec_from_exact(exact)
    w_val, _ = val_data
    assert _rel(reference_predict(spec, w_val), exact.predict_mean(w_val)) < 1e-10
    assert spec.metadata["model"] == "exact" and spec.n_inducing == exact.train_z.shape[0]
