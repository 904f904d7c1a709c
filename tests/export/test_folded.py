"""napas_gpt.export.folded: the folded constants, evaluated with the formula of their
docstring in float64 numpy, equal the literal oracle (napas_gpt.export.oracle) for every
kernel, and so does the kernel row k_m the variance uses."""

from __future__ import annotations

import numpy as np
import pytest
from spec_helpers import in_domain_inputs, make_spec

from napas_gpt.export.folded import FoldedPredictor, fold_constants
from napas_gpt.export.oracle import reference_kernel, reference_predict
from napas_gpt.export.spec import LINEAR_DIMS


def _features(f: FoldedPredictor, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(exp(a_m) (B, M), linear part (B, 2))`` of the folded form."""
    u = (w - f.rbf_shift) * f.rbf_inv
    g = [u]
    if f.periodic:
        theta = (w - f.input_mean) * f.omega
        g += [np.cos(theta), np.sin(theta)]
    a = f.b + np.concatenate(g, axis=1) @ f.G.T - 0.5 * np.sum(u * u, axis=1, keepdims=True)
    return np.exp(a), w[:, list(LINEAR_DIMS)] - f.lin_shift


@pytest.mark.parametrize("kernel", ["rbf", "linear_rbf", "linear_rbf_periodic"])
def test_folded_form_is_the_literal_posterior_mean(kernel):
    spec = make_spec(kernel, m=60, seed=5, variance=True)
    f = fold_constants(spec)
    assert f.n_features == (24 if kernel.endswith("periodic") else 8)
    w = in_domain_inputs(300, seed=2)
    rbf, lin = _features(f, w)
    y = f.output_mean + rbf @ f.weights + (lin @ f.lin_coef if f.linear else 0.0)
    y_ref = reference_predict(spec, w)
    assert np.max(np.abs(y - y_ref)) <= 1e-9 * max(1.0, np.max(np.abs(y_ref)))
    k = rbf + (lin @ f.lin_basis if f.linear else 0.0)
    k_ref = reference_kernel(spec, w)
    assert np.max(np.abs(k - k_ref)) <= 1e-9 * np.max(np.abs(k_ref))


def test_threshold_is_the_squared_std_and_infinite_without_variance():
    with_var = fold_constants(make_spec("rbf", m=10, variance=True))
    assert with_var.var_threshold == pytest.approx(
        make_spec("rbf", m=10, variance=True).std_threshold ** 2
    )
    assert fold_constants(make_spec("rbf", m=10)).var_threshold == np.inf
