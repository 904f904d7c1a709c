"""Tests of the sparse predictors (napas_gpt.gp.sparse) and the sparse run (sparse_experiment)."""

from __future__ import annotations

import copy
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from napas_gpt.data.dataset import paper_split, save_dataset
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.errors import NapasError
from napas_gpt.export.spec import load_spec, reference_predict, reference_std
from napas_gpt.gp.metrics import best_fit_ratio
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.sparse import (
    SparseGPR,
    SubsetOfRegressors,
    fit_sgpr,
    fit_sr_hyperparameters,
)
from napas_gpt.gp.train import TrainConfig, save_checkpoint, train_exact
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin

DT = torch.float64
ROOT = Path(__file__).resolve().parents[2]
GRID = GridSpec(step=0.008, repetitions=3)  # 12 x 12 points, 432 in all
N_TRAIN = 200


@pytest.fixture(scope="module")
def data():
    twin = build_twin(OmegaConf.load(ROOT / "conf" / "twin" / "napas.yaml"))
    ds = grid_experiment(twin, GRID, seed=0)
    split = paper_split(ds, n_train=N_TRAIN, seed=0)
    return ds, split


@pytest.fixture(scope="module")
def exact(data):
    ds, split = data
    model = DisturbanceGP(ds.w[split.train], ds.y[split.train], "linear_rbf_periodic")
    model.initialize_from_physics(pitch=estimate_pitch(ds))
    # A few Adam steps: the tests need sensible, not optimal, hyperparameters.
    train_exact(model, TrainConfig(max_iter=15, min_iter=15, warm_start_points=0, progress=False))
    model.eval()
    return model


def _val(data):
    ds, split = data
    return ds.w[split.val], ds.y[split.val]


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# ---------------------------------------------------------------------- SR algebra
def test_sr_with_all_points_is_the_exact_posterior_mean(data, exact):
    # Z = X: (K^2 + s^2 K)^-1 K y = (K + s^2 I)^-1 y, the exact weights.
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z)
    w_val, _ = _val(data)
    assert _rel(sr.predict(w_val), exact.predict_mean(w_val)) < 1e-6
    assert _rel(sr.posterior_weights(), exact.posterior_weights()) < 1e-5


def test_sr_weights_and_variance_match_a_naive_solve(exact):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::20])
    kz = sr.kernel_matrix(sr.inducing_z)
    kzx = sr.kernel_matrix(sr.inducing_z, sr.train_z)
    s2 = sr.noise_variance().detach()
    normal = kzx @ kzx.mT + s2 * kz
    w_naive = torch.linalg.solve(normal, kzx @ sr.train_y_centered)
    assert _rel(sr.posterior_weights(), w_naive.detach()) < 1e-8
    V = sr.variance_matrix()
    assert _rel(V, (s2 * torch.linalg.inv(normal)).detach()) < 1e-8
    assert torch.equal(V, V.mT)


def test_sr_marginal_likelihood_matches_dense_gaussian(exact):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::10])
    kz = sr.kernel_matrix(sr.inducing_z)
    kzx = sr.kernel_matrix(sr.inducing_z, sr.train_z)
    n = sr.train_z.shape[0]
    Q = kzx.mT @ torch.linalg.solve(kz, kzx)
    cov = Q + sr.noise_variance() * torch.eye(n, dtype=DT)
    dense = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=DT), cov)
    expected = float(dense.log_prob(sr.train_y_centered).detach()) / n
    assert math.isclose(float(sr.marginal_log_likelihood().detach()), expected, rel_tol=1e-8)


def test_sr_hyperparameter_training_improves_evidence_and_leaves_exact_alone(exact):
    before = copy.deepcopy(exact.state_dict())
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::10])
    history = fit_sr_hyperparameters(sr, steps=15, lr=0.02)
    assert history[-1] < history[0]
    assert float(-sr.marginal_log_likelihood().detach()) < history[0]
    for k, v in exact.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_sr_std_warns_once(exact, data):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::10])
    w_val, _ = _val(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, std = sr.predict(w_val[:5], return_std=True)
        sr.predict(w_val[:5], return_std=True)
    assert (
        sum(
            issubclass(c.category, UserWarning) and "overconfident" in str(c.message)
            for c in caught
        )
        == 1
    )
    assert np.all(std >= 0) and std.shape == (5,)


# ---------------------------------------------------------------------- export
def test_spec_parity_with_reference_predict(exact, data):
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[::6])
    ds, split = data
    w_tr = ds.w[split.train]
    spec = sr.to_predictor_spec(
        w_tr.min(0),
        w_tr.max(0),
        clamp=100.0,
        metadata={"dataset_sha256": ds.sha256()},
        include_variance=True,
        std_threshold=1.0,
    )
    w_val, _ = _val(data)
    assert _rel(reference_predict(spec, w_val), sr.predict(w_val)) < 1e-10
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, std = sr.predict(w_val, return_std=True)
    assert np.allclose(reference_std(spec, w_val), std, rtol=1e-8, atol=1e-10)
    assert spec.metadata["model"] == "sr" and spec.n_inducing == sr.num_inducing
    assert spec.metadata["hyperparameters"]["period_m"] == pytest.approx(
        float(exact.rbf.period_length.detach())
    )
    with pytest.raises(NapasError, match="std_threshold"):
        sr.to_predictor_spec(w_tr.min(0), w_tr.max(0), clamp=1.0, include_variance=True)


@pytest.mark.parametrize("kernel", ["rbf", "linear_rbf", "linear_rbf_periodic"])
def test_mean_predictor_matches_sr_predict(exact, data, kernel):
    ds, split = data
    if kernel == exact.kernel_name:
        model = exact
    else:
        model = DisturbanceGP(ds.w[split.train], ds.y[split.train], kernel)
        model.initialize_from_physics(pitch=0.027)
    sr = SubsetOfRegressors.from_exact(model, model.train_z[::7])
    w_val, _ = _val(data)
    fast = sr.mean_predictor()(torch.as_tensor(w_val))
    assert fast.dtype == DT
    assert _rel(fast.numpy(), sr.predict(w_val)) < 1e-10
    spec = sr.to_predictor_spec(ds.w.min(0), ds.w.max(0), clamp=100.0)
    assert spec.kernel == kernel
    assert _rel(reference_predict(spec, w_val), fast.numpy()) < 1e-10


def test_sgpr_eval_mean_equals_exported_sr_mean(exact, data):
    sgpr = SparseGPR.from_exact(exact, exact.train_z[::10])
    z0 = sgpr.inducing_z.detach().clone()
    history, seconds = fit_sgpr(sgpr, iters=15, lr=0.02)
    assert history[-1] < history[0] and seconds > 0
    assert not torch.equal(sgpr.inducing_z.detach(), z0)  # the locations were learned
    sr = sgpr.to_subset_of_regressors()
    assert torch.equal(sr.inducing_z, sgpr.inducing_z.detach())
    w_val, _ = _val(data)
    mean_gp = sgpr.predict_mean(w_val)
    mean_sr = sr.predict(w_val)
    assert _rel(mean_sr, mean_gp) < 1e-8
    ds, split = data
    spec = sr.to_predictor_spec(ds.w.min(0), ds.w.max(0), clamp=100.0)
    assert _rel(reference_predict(spec, w_val), mean_gp) < 1e-8


def test_sgpr_from_physics_builds_and_trains(data):
    ds, split = data
    sgpr = SparseGPR.from_physics(
        ds.w[split.train], ds.y[split.train], "linear_rbf", pitch=0.027, num_inducing=20
    )
    history, _ = fit_sgpr(sgpr, iters=5, lr=0.02)
    assert len(history) == 5 and all(math.isfinite(h) for h in history)
    assert sgpr.num_inducing == 20


# ---------------------------------------------------------------------- bad input
def test_bad_num_inducing_and_hyperparameters(exact):
    n = exact.train_z.shape[0]
    too_many = torch.cat([exact.train_z, exact.train_z[:1] + 0.1])
    with pytest.raises(
        NapasError, match=rf"num_inducing M={n + 1} exceeds the N={n} training points"
    ):
        SubsetOfRegressors.from_exact(exact, too_many)
    with pytest.raises(NapasError, match=rf"M={n + 1} exceeds"):
        SparseGPR.from_exact(exact, too_many)
    with pytest.raises(NapasError, match="must be >= 1"):
        SubsetOfRegressors.from_exact(exact, exact.train_z[:0])
    with pytest.raises(NapasError, match="M x 8"):
        SubsetOfRegressors.from_exact(exact, exact.train_z[:5, :3])
    broken = copy.deepcopy(exact)
    with torch.no_grad():
        broken.rbf.raw_outputscale.fill_(float("nan"))
    with pytest.raises(NapasError, match="not finite"):
        SubsetOfRegressors.from_exact(broken, exact.train_z[:5])
    sr = SubsetOfRegressors.from_exact(exact, exact.train_z[:5])
    with torch.no_grad():
        sr.likelihood.noise_covar.raw_noise.fill_(float("nan"))
    with pytest.raises(NapasError, match="not finite"):
        sr.posterior_weights()


# ---------------------------------------------------------------------- the run
def _run_cfg(tmp_path: Path, ds, **model) -> OmegaConf:
    path = tmp_path / "grid.npz"
    if not path.exists():
        save_dataset(ds, path)
    base = OmegaConf.load(ROOT / "conf" / "model" / "sr.yaml")
    cfg = {
        "data": {"path": str(path), "n_train": N_TRAIN, "val_experiment": None, "seed": 0},
        "kernel": {"name": "linear_rbf_periodic"},
        "model": {**OmegaConf.to_container(base), **model},
        "train": {
            "max_iter": 15,
            "min_iter": 15,
            "warm_start_points": 0,
            "progress": False,
            "checkpoint_every": 0,
        },
    }
    return OmegaConf.create(cfg)


def test_run_sparse_writes_metrics_and_spec(tmp_path, data, exact):
    from napas_gpt.gp.experiment import run_training

    ds, split = data
    ck = save_checkpoint(exact, tmp_path / "exact.pt")
    cfg = _run_cfg(tmp_path, ds, num_inducing=30, selection="kmeans", exact_checkpoint=str(ck))
    out = tmp_path / "run"
    metrics = run_training(cfg, out)  # dispatches to run_sparse for model.name != exact
    on_disk = json.loads((out / "metrics.json").read_text())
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
        "latency_single_us",
        "latency_batch_10k_ms",
    ):
        assert key in on_disk, key
    assert on_disk["model"] == "sr" and on_disk["num_inducing"] == 30 and on_disk["n_hyper"] == 16
    assert on_disk["n_train"] == N_TRAIN
    w_val, y_val = _val(data)
    assert metrics["bfr_exact"] == pytest.approx(best_fit_ratio(y_val, exact.predict_mean(w_val)))
    spec = load_spec(out / "predictor_spec.pt")
    assert spec.metadata["dataset_sha256"] == ds.sha256()
    assert spec.metadata["selection"] == "kmeans"
    assert best_fit_ratio(y_val, reference_predict(spec, w_val)) == pytest.approx(
        metrics["bfr_val"]
    )
    # A checkpoint of other data is refused.
    other = DisturbanceGP(ds.w[split.train][:-1], ds.y[split.train][:-1], "linear_rbf_periodic")
    bad = save_checkpoint(other, tmp_path / "other.pt")
    with pytest.raises(NapasError, match="different data"):
        run_training(_run_cfg(tmp_path, ds, exact_checkpoint=str(bad)), tmp_path / "bad")
    with pytest.raises(NapasError, match="unknown key"):
        run_training(_run_cfg(tmp_path, ds, bogus=1), tmp_path / "bad")


def test_run_sparse_sgpr_trains_exact_model_itself(tmp_path, data):
    ds, _ = data
    cfg = _run_cfg(
        tmp_path, ds, name="sgpr", num_inducing=20, selection="greedy", sgpr_iter=5, lr=0.02
    )
    from napas_gpt.gp.sparse_experiment import run_sparse

    metrics = run_sparse(cfg, tmp_path / "sgpr")
    assert metrics["model"] == "sgpr" and metrics["exact_fit_seconds"] > 0
    assert (tmp_path / "sgpr" / "exact_model.pt").exists()
    assert metrics["n_inducing_parameters"] == 20 * 8
    assert len(metrics["sparse_loss_history"]) == 5
