"""Tests of the inducing-point selection (napas_gpt.gp.selection)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from napas_gpt.data.dataset import paper_split
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.errors import NapasError
from napas_gpt.gp.metrics import best_fit_ratio
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.runner import selection_split
from napas_gpt.gp.selection import SELECTION_METHODS, select_inducing, sr_score
from napas_gpt.gp.sparse import SubsetOfRegressors
from napas_gpt.gp.train import TrainConfig, train_exact
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin

ROOT = Path(__file__).resolve().parents[2]
M = 20
FAST = {"n_candidates": 64, "sgpr_iter": 8, "sgpr_lr": 0.02, "progress": False}


@pytest.fixture(scope="module")
def setup():
    twin = build_twin(twin_config())
    ds = grid_experiment(twin, GridSpec(step=0.008, repetitions=3), seed=0)
    split = paper_split(ds, n_train=200, seed=0)
    model = DisturbanceGP(ds.w[split.train], ds.y[split.train], "linear_rbf_periodic")
    model.initialize_from_physics(pitch=estimate_pitch(ds))
    train_exact(model, TrainConfig(max_iter=15, min_iter=15, warm_start_points=0, progress=False))
    model.eval()
    sel = selection_split(ds, split, 80, seed=1)
    return ds, split, model, sel


def _sel(setup):
    ds, _, _, sel = setup
    return {"selection_w": ds.w[sel], "selection_y": ds.y[sel]}


def test_selection_split_is_disjoint_from_train_and_validation(setup):
    ds, split, _, sel = setup
    assert len(sel) == 80 and len(np.unique(sel)) == 80
    assert not np.isin(sel, split.train).any()
    assert not np.isin(sel, split.val).any()
    assert np.isin(ds.experiment[sel], split.train_experiments).all()


@pytest.mark.parametrize("method", SELECTION_METHODS)
def test_methods_return_m_distinct_valid_points_reproducibly(setup, method):
    ds, _, model, sel = setup
    a = select_inducing(method, model, M, seed=3, **_sel(setup), **FAST)
    b = select_inducing(method, model, M, seed=3, **_sel(setup), **FAST)
    assert a.method == method and a.seconds > 0
    assert a.points.shape == (M, 8) and a.points.dtype == torch.float64
    assert torch.isfinite(a.points).all()
    assert torch.unique(a.points, dim=0).shape[0] == M
    assert torch.equal(a.points, b.points)
    assert a.score == pytest.approx(b.score)
    if method == "sgpr":
        assert a.indices is None and a.sgpr is not None
    else:
        assert len(np.unique(a.indices)) == M
        assert torch.equal(a.points, model.train_z[a.indices])
    # The score is the SR (exact hyperparameters) BFR on the selection split.
    assert a.score == pytest.approx(sr_score(model, a.points, ds.w[sel], ds.y[sel]))


def test_random_best_of_scores_on_the_selection_split_only(setup):
    ds, split, model, sel = setup
    res = select_inducing("random_best_of", model, M, seed=0, **_sel(setup), **FAST)
    sr = SubsetOfRegressors.from_exact(model, res.points)
    assert res.score == pytest.approx(best_fit_ratio(ds.y[sel], sr.predict(ds.w[sel])), abs=1e-9)
    # It is the best of the screened candidates and the batched screening is accurate.
    assert res.score == pytest.approx(res.info["screened_best"], abs=1e-6)
    for r in res.info["refit"]:
        assert r["screened"] == pytest.approx(r["stable"], abs=1e-6)
    # A different selection split gives a different ranking/score: the split is what is used.
    half = sel[: len(sel) // 2]
    other = select_inducing(
        "random_best_of", model, M, seed=0, selection_w=ds.w[half], selection_y=ds.y[half], **FAST
    )
    assert other.score == pytest.approx(
        best_fit_ratio(
            ds.y[half], SubsetOfRegressors.from_exact(model, other.points).predict(ds.w[half])
        )
    )
    assert other.score != pytest.approx(res.score)
    with pytest.raises(NapasError, match="needs a selection split"):
        select_inducing("random_best_of", model, M, seed=0, **FAST)


def test_random_seeds_differ(setup):
    _, _, model, _ = setup
    for method in ("random_best_of", "kmeans"):
        a = select_inducing(method, model, M, seed=0, **_sel(setup), **FAST)
        b = select_inducing(method, model, M, seed=1, **_sel(setup), **FAST)
        assert not np.array_equal(np.sort(a.indices), np.sort(b.indices)), method


def test_greedy_is_pivoted_cholesky(setup):
    _, _, model, _ = setup
    res = select_inducing("greedy", model, 10, seed=0, progress=False)
    K = model.kernel_matrix(model.train_z).detach().numpy()
    # Naive reference: residual variance of K conditioned on the pivots chosen so far.
    piv: list[int] = []
    for _ in range(10):
        if piv:
            kp = K[:, piv]
            resid = np.diag(K) - np.einsum(
                "ij,ij->i", kp, np.linalg.solve(K[np.ix_(piv, piv)], kp.T).T
            )
        else:
            resid = np.diag(K).copy()
        resid[piv] = -np.inf
        piv.append(int(np.argmax(resid)))
    assert res.indices.tolist() == piv
    assert res.score is None  # no selection split given


def test_kmeans_with_m_equal_n_takes_every_point(setup):
    _, _, model, _ = setup
    n = model.train_z.shape[0]
    res = select_inducing("kmeans", model, n, seed=0, progress=False, kmeans_iter=3)
    assert sorted(res.indices.tolist()) == list(range(n))


def test_bad_arguments(setup):
    _, _, model, _ = setup
    n = model.train_z.shape[0]
    with pytest.raises(NapasError, match="unknown selection method"):
        select_inducing("best", model, M, seed=0)
    with pytest.raises(NapasError, match=rf"M={n + 1} exceeds the N={n} training points"):
        select_inducing("greedy", model, n + 1, seed=0)
    with pytest.raises(NapasError, match=">= 1"):
        select_inducing("kmeans", model, 0, seed=0)
    with pytest.raises(NapasError, match="both selection_w and selection_y"):
        select_inducing("greedy", model, M, seed=0, selection_w=np.zeros((3, 8)))
