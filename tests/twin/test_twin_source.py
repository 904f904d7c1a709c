"""``twin.source.dataset_from_config``: the user's file when one is named, else the twin."""

from __future__ import annotations

import numpy as np
import pytest

from napas_gpt.data.dataset import save_dataset
from napas_gpt.errors import NapasError
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin
from napas_gpt.twin.source import dataset_from_config

# A 4 x 4 grid of 2 repetitions: a second or so of twin work.
SMALL_GRID = {"x_min": 0.02, "x_max": 0.026, "y_min": 0.03, "y_max": 0.036, "repetitions": 2}


def _twin_cfg(seed: int) -> dict:
    return {**twin_config(), "seed": seed}


def test_without_a_file_it_runs_the_grid_experiment_of_the_configured_twin():
    """The same arrays as the grid experiment run by hand, with the twin's own seed."""
    cfg = {"twin": _twin_cfg(3), "grid": SMALL_GRID}
    ds = dataset_from_config(cfg)
    direct = grid_experiment(build_twin(_twin_cfg(3)), GridSpec(**SMALL_GRID), seed=3)
    assert len(ds.fz) == 16 * 2
    for name in ("w", "fz", "fz_ff", "experiment"):
        assert np.array_equal(getattr(ds, name), getattr(direct, name)), name
    other = dataset_from_config({"twin": _twin_cfg(4), "grid": SMALL_GRID})
    assert not np.array_equal(other.fz, ds.fz)  # the seed reaches the experiment


def test_a_named_file_is_loaded_instead_of_the_twin(tmp_path):
    """``data.path`` wins over the twin: the file's arrays come back exactly (a twin section
    that could not even be built is not touched)."""
    made = grid_experiment(build_twin(_twin_cfg(1)), GridSpec(**SMALL_GRID), seed=1)
    path = save_dataset(made, tmp_path / "grid.npz")
    ds = dataset_from_config({"data": {"path": str(path)}, "twin": None, "grid": None})
    for name in ("w", "fz", "fz_ff", "experiment"):
        assert np.array_equal(getattr(ds, name), getattr(made, name)), name


def test_a_mapping_without_a_file_is_a_one_line_error():
    with pytest.raises(NapasError, match="needs data.path") as err:
        dataset_from_config({"data": {"mapping": "mylab"}})
    assert "\n" not in str(err.value)
