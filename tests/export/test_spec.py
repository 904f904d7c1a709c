"""Tests of napas_gpt.export.spec (the spec, its validation and file format) and of the
oracle (napas_gpt.export.oracle). Parity criterion: see ``spec_helpers.py``."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from spec_helpers import (
    MEAN,
    SCALE,
    in_domain_inputs,
    make_spec,
)

from napas_gpt.data.dataset import INPUT_NAMES
from napas_gpt.errors import NapasError
from napas_gpt.export import (
    PredictorSpec,
    load_spec,
    reference_kernel,
    save_spec,
)


# ---------------------------------------------------------------------- oracle and spec
def test_reference_matches_physical_eq9() -> None:
    """The oracle equals eq. 9 written in physical units (periodic term on w - w')."""
    spec = make_spec("linear_rbf_periodic", m=5)
    w = in_domain_inputs(3)
    wi = spec.input_mean + spec.inducing * spec.input_scale  # inducing points, physical
    lam_phys = spec.rbf_lengthscale * spec.input_scale
    for b in range(3):
        for j in range(5):
            d = w[b] - wi[j]
            expo = -np.sum(d**2 / (2 * lam_phys**2))
            expo -= np.sum(np.sin(np.pi * d / spec.period) ** 2) / (
                2 * spec.periodic_lengthscale**2
            )
            k = spec.outputscale * np.exp(expo)
            for i, v in enumerate((0, 1)):
                zc = (w[b, v] - spec.input_mean[v]) / spec.input_scale[v] - spec.linear_offset[i]
                zc2 = spec.inducing[j, v] - spec.linear_offset[i]
                k += spec.linear_variance[i] * zc * zc2
            assert reference_kernel(spec, w[b : b + 1])[0, j] == pytest.approx(k, rel=1e-12)


def test_spec_roundtrip_weights_only(tmp_path: Path) -> None:
    spec = make_spec("linear_rbf_periodic", m=20, variance=True)
    path = save_spec(spec, tmp_path / "spec.pt")
    raw = torch.load(path, weights_only=True)
    assert raw["kernel"] == "linear_rbf_periodic" and raw["inducing"].dtype == torch.float64
    back = load_spec(path)
    for name in ("inducing", "weights", "variance_matrix", "input_scale", "linear_offset"):
        np.testing.assert_array_equal(getattr(back, name), getattr(spec, name))
    assert back.period == spec.period and back.metadata == spec.metadata
    assert not list(tmp_path.glob(".spec.pt.*")), "atomic write left a temp file"


@pytest.mark.parametrize(
    "field", ["weights", "inducing", "rbf_lengthscale", "input_mean", "outputscale", "period"]
)
def test_nan_spec_rejected(field: str) -> None:
    spec = make_spec("linear_rbf_periodic", m=10)
    value = getattr(spec, field)
    if isinstance(value, np.ndarray):
        value = value.copy()
        value.flat[0] = np.nan
    else:
        value = float("nan")
    with pytest.raises(NapasError, match=f"predictor spec has NaN in {field}"):
        make_spec("linear_rbf_periodic", m=10, **{field: value})


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"inducing": np.zeros((0, 8)), "weights": np.zeros(0)}, "M=0"),
        ({"inducing": np.zeros((10, 7))}, r"inducing must have shape \(M, 8\)"),
        ({"weights": np.zeros(9)}, r"weights must have shape \(10,\)"),
        ({"rbf_lengthscale": -np.ones(8)}, "rbf_lengthscale must be > 0"),
        ({"input_scale": np.zeros(8)}, "input_scale must be > 0"),
        ({"period": None}, "needs field period"),
        ({"input_names": list(reversed(INPUT_NAMES))}, "canonical order"),
        ({"domain_low": MEAN + SCALE, "domain_high": MEAN - SCALE}, "domain_low > domain_high"),
        ({"std_threshold": 1.0}, "must be given together"),
        ({"clamp": float("inf")}, "non-finite value in clamp"),
        ({"metadata": {"x": object()}}, "unsupported type"),
    ],
)
def test_bad_spec_rejected(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(NapasError, match=match):
        make_spec("linear_rbf_periodic", m=10, **overrides)


def test_unknown_kernel_rejected() -> None:
    with pytest.raises(NapasError, match="kernel must be one of"):
        make_spec("matern", m=10)


def test_field_for_other_kernel_rejected() -> None:
    with pytest.raises(NapasError, match="does not use it"):
        make_spec("rbf", m=10, period=0.027, periodic_lengthscale=1.0)


def test_spec_file_loads_with_plain_torch(artifacts: dict[str, Path]) -> None:
    raw = torch.load(io.BytesIO(artifacts["spec"].read_bytes()), weights_only=True)
    assert PredictorSpec.from_dict(raw).n_inducing == 20


def test_a_folder_given_as_an_archive_is_called_a_folder(tmp_path):
    from napas_gpt.export.spec import open_checked_zip

    with pytest.raises(NapasError, match=r"^predictor file .* is a folder, not a file$"):
        open_checked_zip(tmp_path, "predictor file")
    with pytest.raises(NapasError, match=r"does not exist$"):
        open_checked_zip(tmp_path / "missing.pt", "predictor file")


def test_a_torchscript_predictor_given_as_a_spec_says_so(tmp_path):
    """An easy mix-up (predictor.pt for predictor_spec.pt): one line, not torch's
    weights_only advice."""
    import zipfile

    from napas_gpt.export.spec import load_spec

    path = tmp_path / "predictor.pt"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", b"")
        zf.writestr("archive/code/__torch__/m.py", b"")
    with pytest.raises(
        NapasError, match="is an exported TorchScript predictor .*not a predictor_spec"
    ):
        load_spec(path)
