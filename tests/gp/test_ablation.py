"""Tests of train.init (napas_gpt.gp.runner.initialize_model) and the init ablation."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from napas_gpt.errors import NapasError
from napas_gpt.gp.ablation import init_ablation, init_ablation_table
from napas_gpt.gp.config import ModelConfig, train_config
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.runner import initialize_model
from napas_gpt.testing import small_twin_split

N_TRAIN = 150


@pytest.fixture(scope="module")
def data():
    return small_twin_split(n_train=N_TRAIN)


def _model(data, kernel="linear_rbf_periodic"):
    ds, split = data
    return DisturbanceGP(ds.w[split.train], ds.y[split.train], kernel)


def test_default_init_keeps_gpytorchs_start_and_physics_sets_the_pitch(data):
    ds, split = data
    train_ds = ds.subset(np.isin(ds.experiment, split.train_experiments))
    fresh = _model(data)
    untouched = {k: v.clone() for k, v in fresh.state_dict().items()}
    assert initialize_model(fresh, "default", train_ds) is None
    assert all(torch.equal(v, untouched[k]) for k, v in fresh.state_dict().items())
    assert float(fresh.rbf.period_length.detach()) == pytest.approx(np.log(2.0))  # softplus(0) m
    physics = _model(data)
    pitch = initialize_model(physics, "physics", train_ds)
    assert 0.02 < pitch < 0.035
    assert float(physics.rbf.period_length.detach()) == pytest.approx(pitch)
    with pytest.raises(NapasError, match="train.init='fft'; valid: physics, default"):
        initialize_model(physics, "fft", train_ds)


def test_train_init_default_is_physics():
    assert train_config({}).init == "physics"
    assert train_config({"train": {"init": "default"}}).init == "default"


def _cfg():
    return OmegaConf.create(
        {
            "data": {"path": None, "n_train": N_TRAIN, "val_experiment": None, "seed": 0},
            "kernel": {"name": "rbf"},
            "model": {**asdict(ModelConfig(name="exact")), "num_inducing": None},
            "train": {
                "max_iter": 10,
                "min_iter": 10,
                "warm_start_points": 0,
                "progress": False,
                "checkpoint_every": 0,
            },
        }
    )


def test_init_ablation_trains_the_missing_pairs_and_tabulates(data, tmp_path):
    ds, _ = data
    reused = {"kernel": "rbf", "init": "physics", "bfr_val": 12.345}
    rows = init_ablation(_cfg(), ds, tmp_path, ["rbf", "linear_rbf_periodic"], existing=[reused])
    assert [(r["kernel"], r["init"]) for r in rows] == [
        ("rbf", "physics"),
        ("linear_rbf_periodic", "physics"),
        ("rbf", "default"),
        ("linear_rbf_periodic", "default"),
    ]
    assert rows[0]["bfr_val"] == 12.345  # reused, not retrained
    assert rows[2]["pitch_fft_m"] is None and rows[1]["pitch_fft_m"] > 0
    assert (tmp_path / "kernel=rbf,init=default" / "model.pt").exists()
    table = init_ablation_table(rows)
    assert table.splitlines()[0] == (
        "| kernel | BFR % (init=physics) | BFR % (init=default) | paper Table 1 |"
    )
    assert "| rbf | 12.35 | " in table and table.endswith("| 85.77 |")
    with pytest.raises(NapasError, match="init 'x'"):
        init_ablation(_cfg(), ds, tmp_path, ["rbf"], inits=["x"])
