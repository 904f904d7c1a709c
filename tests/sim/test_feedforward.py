"""napas_gpt.sim.feedforward: predictor files for another input layout are refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.sim.feedforward import load_feedforward_predictor

FS = 2000.0
TS = 1.0 / FS


def test_predictor_for_another_input_layout_is_refused(tmp_path):
    from napas_gpt.data.dataset import INPUT_NAMES
    from napas_gpt.export import PredictorSpec

    rng = np.random.default_rng(0)
    spec = PredictorSpec(
        kernel="rbf",
        input_mean=np.full(8, 0.01),
        input_scale=np.full(8, 0.02),
        output_mean=0.0,
        inducing=rng.standard_normal((5, 8)),
        weights=rng.standard_normal(5),
        outputscale=1.0,
        rbf_lengthscale=np.ones(8),
        domain_low=np.full(8, -1.0),
        domain_high=np.full(8, 1.0),
        clamp=10.0,
    )
    data = spec.to_dict()
    data["input_names"] = ["x", "y"] + list(INPUT_NAMES[2:])  # someone else's layout
    path = tmp_path / "foreign_spec.pt"
    torch.save(data, path)
    with pytest.raises(NapasError, match="foreign_spec.pt"):
        load_feedforward_predictor(path)
