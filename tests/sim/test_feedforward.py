"""napas_gpt.sim.feedforward: predictor files for another input layout are refused."""

from __future__ import annotations

import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.sim.feedforward import load_feedforward_predictor
from napas_gpt.testing import carrier_spec


def test_predictor_for_another_input_layout_is_refused(tmp_path):
    from napas_gpt.data.dataset import INPUT_NAMES

    spec = carrier_spec()
    data = spec.to_dict()
    data["input_names"] = ["x", "y"] + list(INPUT_NAMES[2:])  # someone else's layout
    path = tmp_path / "foreign_spec.pt"
    torch.save(data, path)
    with pytest.raises(NapasError, match="foreign_spec.pt"):
        load_feedforward_predictor(path)
