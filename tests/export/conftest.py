"""Fixtures shared by the export tests: per-kernel parity cases, an out-of-domain case and
a set of saved artifacts (each built once per test module)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from spec_helpers import MEAN, N_TEST, SCALE, in_domain_inputs, make_spec

from napas_gpt.export import (
    KERNELS,
    reference_out_of_domain,
    reference_predict,
    reference_std,
    save_spec,
    save_torch_export,
    save_torchscript,
)


@pytest.fixture(scope="module", params=KERNELS)
def case(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """Spec (M=200), 10k inputs and oracle output, once per kernel."""
    spec = make_spec(request.param, seed=KERNELS.index(request.param))
    w = in_domain_inputs(N_TEST)
    return {
        "kernel": request.param,
        "spec": spec,
        "w": w,
        "y_ref": reference_predict(spec, w),
        "dir": tmp_path_factory.mktemp(request.param),
    }


@pytest.fixture(scope="module")
def ood_case(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    spec0 = make_spec("linear_rbf_periodic", m=40, variance=True, seed=7)
    rng = np.random.default_rng(3)
    w = in_domain_inputs(400, seed=4)
    w[:40] = MEAN + rng.uniform(-5, 5, (40, 8)) * SCALE  # some outside the box
    for v in range(8):  # each dimension just outside, low and high
        w[40 + v] = MEAN
        w[40 + v, v] = spec0.domain_high[v] + 1e-3 * SCALE[v]
        w[48 + v] = MEAN
        w[48 + v, v] = spec0.domain_low[v] - 1e-3 * SCALE[v]
    w[56, 3] = np.nan
    w[57, 0] = np.inf
    w[58, 7] = -np.inf
    finite = np.isfinite(w).all(1)
    std = reference_std(spec0, w[finite])
    y_ref = reference_predict(spec0, w[finite])
    # threshold in a wide gap of the std distribution (no ties within rounding)
    srt = np.sort(std)
    gaps = np.diff(srt[len(srt) // 4 : 3 * len(srt) // 4])
    i = int(np.argmax(gaps)) + len(srt) // 4
    threshold = 0.5 * (srt[i] + srt[i + 1])
    clamp = 0.6 * float(np.max(np.abs(y_ref)))
    spec = make_spec(
        "linear_rbf_periodic", m=40, variance=True, seed=7, std_threshold=threshold, clamp=clamp
    )
    expected_ood = reference_out_of_domain(spec, w)
    expected_y = np.zeros(len(w))
    expected_y[finite] = np.clip(y_ref, -clamp, clamp)
    assert expected_ood.sum() > 60 and (~expected_ood).sum() > 100  # both classes present
    assert (np.abs(y_ref) > clamp).any()
    return {
        "spec": spec,
        "w": w,
        "ood": expected_ood,
        "y": expected_y,
        "std": std,
        "finite": finite,
        "dir": tmp_path_factory.mktemp("ood"),
    }


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("artifacts")
    spec = make_spec("linear_rbf", m=20)
    return {
        "pt": save_torchscript(spec, d / "predictor.pt"),
        "pt2": save_torch_export(spec, d / "predictor.pt2"),
        "spec": save_spec(spec, d / "spec.pt"),
        "dir": d,
    }
