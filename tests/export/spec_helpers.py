"""Shared by the tests of napas_gpt.export: a realistic random spec and the parity check.

Parity criterion: for a batch of 10k in-domain inputs, every exported predictor must
satisfy ``max_b |y_b - y_ref_b| <= 1e-10 * max_b |y_ref_b|`` against the literal numpy
oracle :func:`~napas_gpt.export.oracle.reference_predict`. The error is normalised by the
output range (an infinity-norm relative error) rather than per sample, because the F_z
prediction crosses zero: a per-sample relative error is meaningless at a zero crossing,
while an error of 1e-10 of the force range is what matters for a feedforward.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from napas_gpt.export import PredictorSpec, find_c_compiler

RTOL = 1e-10
N_TEST = 10_000
SCALE = np.array([0.026, 0.026, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
MEAN = np.array([0.012, -0.021, 1e-4, -2e-4, 1.5e-3, 1e-5, -1e-5, 2e-5])
CC = find_c_compiler()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc/gcc/clang) on PATH")


def make_spec(
    kernel: str,
    *,
    m: int = 200,
    seed: int = 0,
    variance: bool = False,
    clamp: float = 1e6,
    **overrides: Any,
) -> PredictorSpec:
    """A random but realistic spec: standardised Z ~ N(0,1), lengthscales 0.2-2, p = 27 mm."""
    rng = np.random.default_rng(seed)
    kw: dict[str, Any] = dict(
        kernel=kernel,
        input_mean=MEAN,
        input_scale=SCALE,
        output_mean=0.3,
        inducing=rng.standard_normal((m, 8)),
        weights=rng.standard_normal(m),
        outputscale=1.7,
        rbf_lengthscale=rng.uniform(0.2, 2.0, 8),
        domain_low=MEAN - 3.0 * SCALE,
        domain_high=MEAN + 3.0 * SCALE,
        clamp=clamp,
        metadata={
            "package_version": "0.1.0",
            "dataset_sha256": "ab" * 32,
            "model": "sr",
            "created": "2024-01-01T00:00:00Z",
            "hyperparameters": {"noise_variance": 0.01},
        },
    )
    if kernel == "linear_rbf_periodic":
        kw.update(period=0.027, periodic_lengthscale=0.7)
    if kernel != "rbf":
        kw.update(linear_variance=[0.3, 0.5], linear_offset=[0.1, -0.2])
    if variance:
        a = rng.standard_normal((m, m)) / m
        kw.update(variance_matrix=a @ a.T, std_threshold=1.0)
    kw.update(overrides)
    return PredictorSpec(**kw)


def in_domain_inputs(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return MEAN + rng.uniform(-2.5, 2.5, (n, 8)) * SCALE


def assert_parity(y: Any, y_ref: np.ndarray) -> None:
    y = np.asarray(y, dtype=np.float64)
    assert y.shape == y_ref.shape
    err = np.max(np.abs(y - y_ref)) / np.max(np.abs(y_ref))
    assert err <= RTOL, f"normwise relative error {err:.3e} > {RTOL}"


def _check_ood(y: Any, ood: Any, case: dict[str, Any]) -> None:
    y, ood = np.asarray(y), np.asarray(ood)
    np.testing.assert_array_equal(ood.astype(bool), case["ood"])
    assert np.isfinite(y).all() and (np.abs(y) <= case["spec"].clamp).all()
    assert (y[~case["finite"]] == 0.0).all()
    np.testing.assert_allclose(y, case["y"], rtol=0, atol=RTOL * case["spec"].clamp)
