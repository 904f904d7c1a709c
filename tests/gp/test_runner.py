"""Tests of napas_gpt.gp.runner: one training run, exact or sparse, on a given dataset."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
from omegaconf import OmegaConf

from napas_gpt.errors import NapasError
from napas_gpt.gp.config import ModelConfig
from napas_gpt.gp.metrics import best_fit_ratio
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.runner import run_training
from napas_gpt.gp.train import save_checkpoint
from napas_gpt.testing import quick_exact_model, small_twin_split

N_TRAIN = 200


@pytest.fixture(scope="module")
def data():
    return small_twin_split(n_train=N_TRAIN)


@pytest.fixture(scope="module")
def exact(data):
    return quick_exact_model(*data)


def run_cfg(**model) -> OmegaConf:
    """A hand-made run config (no Hydra): ``model=sr`` defaults with ``model`` merged in."""
    cfg = {
        "data": {"path": None, "n_train": N_TRAIN, "val_experiment": None, "seed": 0},
        "kernel": {"name": "linear_rbf_periodic"},
        "model": {**asdict(ModelConfig(name="sr")), **model},
        "train": {
            "max_iter": 15,
            "min_iter": 15,
            "warm_start_points": 0,
            "progress": False,
            "checkpoint_every": 0,
        },
    }
    return OmegaConf.create(cfg)


def test_sparse_run_reports_metrics_and_the_posterior(tmp_path, data, exact):
    ds, split = data
    ck = save_checkpoint(exact, tmp_path / "exact.pt")
    cfg = run_cfg(num_inducing=30, selection="kmeans", exact_checkpoint=str(ck))
    run = run_training(cfg, tmp_path / "run", ds)
    m = run.metrics
    for key in (
        "kernel",
        "model",
        "n_train",
        "n_hyper",
        "bfr_val",
        "bfr_exact",
        "nll",
        "fit_seconds",
        "num_inducing",
        "selection",
        "selection_seconds",
    ):
        assert key in m, key
    assert m["model"] == "sr" and m["num_inducing"] == 30 and m["n_hyper"] == 16
    assert m["n_train"] == N_TRAIN and m["exact_fit_seconds"] is None
    w_val, y_val = ds.w[split.val], ds.y[split.val]
    assert m["bfr_exact"] == pytest.approx(best_fit_ratio(y_val, exact.predict_mean(w_val)))
    assert run.posterior is not None and run.posterior.n_inducing == 30
    assert run.exact is not None and run.exact.n_inducing == N_TRAIN
    np.testing.assert_array_equal(run.train_w, ds.w[split.train])
    np.testing.assert_array_equal(run.w_val, w_val)
    assert not (tmp_path / "run" / "metrics.json").exists()  # the export stage writes it


def test_bad_sparse_runs_are_refused(tmp_path, data):
    ds, split = data
    other = DisturbanceGP(ds.w[split.train][:-1], ds.y[split.train][:-1], "linear_rbf_periodic")
    bad = save_checkpoint(other, tmp_path / "other.pt")
    with pytest.raises(NapasError, match="different data"):
        run_training(run_cfg(exact_checkpoint=str(bad)), tmp_path / "bad", ds)
    with pytest.raises(NapasError, match="unknown key"):
        run_training(run_cfg(bogus=1), tmp_path / "bad", ds)
    with pytest.raises(NapasError, match="model.selection='nope'"):
        run_training(run_cfg(selection="nope"), tmp_path / "bad", ds)
    with pytest.raises(NapasError, match="model.name='gp'"):
        run_training(run_cfg(name="gp"), tmp_path / "bad", ds)


def test_sgpr_run_trains_the_exact_model_itself(tmp_path, data):
    ds, _ = data
    cfg = run_cfg(name="sgpr", num_inducing=20, selection="greedy", sgpr_iter=5, lr=0.02)
    run = run_training(cfg, tmp_path / "sgpr", ds)
    m = run.metrics
    assert m["model"] == "sgpr" and m["exact_fit_seconds"] > 0
    assert (tmp_path / "sgpr" / "exact_model.pt").exists()
    assert m["n_inducing_parameters"] == 20 * 8
    assert len(m["sparse_loss_history"]) == 5


def test_exact_run_checkpoints_and_reports(tmp_path, data):
    ds, split = data
    cfg = run_cfg(name="exact", num_inducing=None, selection=None)
    run = run_training(cfg, tmp_path / "exact", ds)
    m = run.metrics
    assert (tmp_path / "exact" / "model.pt").is_file()
    assert m["model"] == "exact" and m["num_inducing"] is None and run.posterior is None
    assert m["iterations"] == 15 and m["n_val"] == len(split.val)
    assert 0 < m["bfr_val"] <= 100 and m["pitch_fft_m"] > 0


def test_sparse_points_train_the_sparse_model_on_more_than_the_exact_subsample(tmp_path, data):
    ds, split = data
    pool = int(np.isin(ds.experiment, split.train_experiments).sum())
    cfg = run_cfg(
        num_inducing=20,
        selection="sgpr",
        sgpr_iter=3,
        sparse_points=10**6,
        selection_points=0,
    )
    run = run_training(cfg, tmp_path / "run", ds)
    m = run.metrics
    assert m["n_train"] == N_TRAIN and m["n_train_sparse"] == pool
    assert run.train_w.shape == (pool, 8)  # the exported box covers every point used
    # The SR run on SGPR points also reports SGPR's own held-out BFR.
    assert np.isfinite(m["bfr_sgpr"]) and np.isfinite(m["bfr_val"])
    assert m["bfr_sgpr_seconds"] >= 0


def test_sparse_points_keep_the_exact_subsample_and_the_selection_split_apart(data):
    from napas_gpt.gp.runner import selection_split, sparse_points

    ds, split = data
    sel = selection_split(ds, split, 50, seed=1)
    idx = sparse_points(ds, split, 230, sel, seed=2)
    assert len(idx) == 230 and set(split.train) <= set(idx)
    pool = np.isin(ds.experiment, split.train_experiments).sum() - len(sel)
    assert len(sparse_points(ds, split, 10**6, sel, seed=2)) == pool
    assert not set(sel) & set(idx)
    assert not np.isin(ds.experiment[idx], [split.val_experiment]).any()
    assert np.array_equal(sparse_points(ds, split, 10, sel, seed=2), split.train)
    with pytest.raises(NapasError, match="sparse_points"):
        sparse_points(ds, split, 0, sel, seed=2)


def test_random_best_of_without_a_selection_split_names_selection_points(tmp_path, data):
    """Was: 'the training repetitions have no points left beyond data.n_train', with 300
    points left; the cause is model.selection_points=0."""
    ds, _ = data
    cfg = run_cfg(num_inducing=10, selection="random_best_of", n_candidates=3, selection_points=0)
    with pytest.raises(NapasError, match="model.selection_points must be >= 2, got 0"):
        run_training(cfg, tmp_path / "run", ds)
