import math
import warnings

import numpy as np
import pytest
import torch

from napas_gpt.data.dataset import paper_split
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import count_hyperparameters
from napas_gpt.gp.metrics import best_fit_ratio
from napas_gpt.gp.mll import NumericalWarning
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.train import (
    TrainConfig,
    load_checkpoint,
    save_checkpoint,
    train_exact,
    warm_start_stages,
)


@pytest.fixture(scope="module")
def trained(small_dataset):
    sp = paper_split(small_dataset, n_train=400, seed=0)
    pitch = estimate_pitch(small_dataset)
    m = DisturbanceGP(small_dataset.w[sp.train], small_dataset.y[sp.train], "linear_rbf_periodic")
    m.initialize_from_physics(pitch=pitch)
    res = train_exact(
        m, TrainConfig(max_iter=40, warm_start_points=200, warm_start_max_iter=60, progress=False)
    )
    return m, res, sp


def test_training_improves_likelihood_and_predicts(trained, small_dataset):
    m, res, sp = trained
    assert res.history[-1] < res.history[0]
    bfr = best_fit_ratio(small_dataset.y[sp.val], m.predict_mean(small_dataset.w[sp.val]))
    # 400 points on a coarse 4 mm grid (the 3rd ripple harmonic is barely sampled), held-out
    # repetition with its own pose offsets: far from the paper-size result, far above 0.
    assert bfr > 45.0
    assert count_hyperparameters(m) == 16


def test_periodic_term_keeps_physical_period(trained):
    m, _, _ = trained
    assert 0.024 < float(m.rbf.period_length.detach()) < 0.030  # metres, not standardised units
    assert torch.allclose(m.rbf.input_scale.reshape(-1), m.input_scale)


def test_checkpoint_roundtrip(tmp_path, trained, small_dataset):
    m, _, sp = trained
    p = save_checkpoint(m, tmp_path / "model.pt", extra={"note": "x"})
    m2, extra = load_checkpoint(p)
    w = small_dataset.w[sp.val][:50]
    assert np.allclose(m.predict_mean(w), m2.predict_mean(w), rtol=1e-12, atol=1e-12)
    assert extra == {"note": "x"}


def test_corrupt_checkpoint_is_one_line_error(tmp_path):
    p = tmp_path / "model.pt"
    p.write_bytes(b"garbage" * 10)
    with pytest.raises(NapasError, match="not a readable napas_gpt checkpoint"):
        load_checkpoint(p)


def test_training_is_seeded(small_dataset):
    sp = paper_split(small_dataset, n_train=150, seed=0)

    def fit():
        m = DisturbanceGP(small_dataset.w[sp.train], small_dataset.y[sp.train], "rbf")
        m.initialize_from_physics(pitch=0.027)
        train_exact(
            m, TrainConfig(max_iter=5, warm_start_points=100, warm_start_max_iter=5, progress=False)
        )
        return m.hyperparameters()

    assert fit() == fit()


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, small_dataset):
    sp = paper_split(small_dataset, n_train=100, seed=0)
    m = DisturbanceGP(small_dataset.w[sp.train], small_dataset.y[sp.train], "rbf")
    m.initialize_from_physics(pitch=0.027)
    good = {k: v.clone() for k, v in m.state_dict().items()}
    calls = {"n": 0}
    orig = m.marginal_log_likelihood

    def flaky():
        calls["n"] += 1
        return orig() * (math.nan if calls["n"] >= 3 else 1.0)

    m.marginal_log_likelihood = flaky
    ckpt = tmp_path / "model.pt"
    with pytest.raises(
        NapasError, match="training diverged: loss is nan at iteration 2.*last good checkpoint kept"
    ):
        train_exact(
            m, TrainConfig(max_iter=10, warm_start_points=0, progress=False), checkpoint_path=ckpt
        )
    assert ckpt.exists()
    m2, _ = load_checkpoint(ckpt)
    # the kept state is finite and is the state after the last finite step, not the initial one
    assert all(torch.isfinite(p).all() for p in m2.parameters())
    assert not torch.equal(
        m2.state_dict()["covar_module.raw_lengthscale"], good["covar_module.raw_lengthscale"]
    )


def test_non_pd_covariance_gets_jitter_with_warning(small_dataset):
    w, y = small_dataset.w[:200], small_dataset.y[:200]
    m = DisturbanceGP(w, y, "rbf", noise_lower_bound=1e-14)
    m.initialize_from_physics(pitch=0.027)
    # Lengthscales far beyond the data and no noise make K numerically rank one; the small
    # negative shift stands for the rounding that makes such a K indefinite on real data.
    m.rbf.lengthscale = torch.full((1, 8), 1e4, dtype=torch.float64)
    m.likelihood.noise = 1e-13
    kernel_matrix = m.kernel_matrix
    m.kernel_matrix = lambda z1, z2=None: (
        kernel_matrix(z1, z2) - 1e-5 * torch.eye(z1.shape[0], dtype=torch.float64)
    )
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        value = m.marginal_log_likelihood()
    assert torch.isfinite(value)
    assert any(issubclass(r.category, NumericalWarning) for r in rec)


def test_bad_inputs_to_model():
    with pytest.raises(NapasError, match="N x 8"):
        DisturbanceGP(np.zeros((5, 7)), np.zeros(5))
    with pytest.raises(NapasError, match="unknown kernel"):
        DisturbanceGP(np.zeros((5, 8)), np.zeros(5), "matern")
    with pytest.raises(NapasError, match="train.device=cuda"):
        from napas_gpt.gp.train import resolve_device

        if torch.cuda.is_available():
            pytest.skip("CUDA present")
        resolve_device("cuda")


def test_warm_start_stages():
    assert warm_start_stages(1000, 3600) == [1000]
    assert warm_start_stages([2000, 1000, 5000], 3600) == [1000, 2000]  # sorted, >= N dropped
    assert warm_start_stages(0, 3600) == [] and warm_start_stages([], 10) == []
    with pytest.raises(NapasError, match="train.warm_start_points"):
        warm_start_stages(-5, 10)
    with pytest.raises(NapasError, match="train.warm_start_points"):
        warm_start_stages([100, 2.5], 1000)


def test_staged_warm_start_counts_every_stage(small_dataset):
    sp = paper_split(small_dataset, n_train=300, seed=0)
    m = DisturbanceGP(small_dataset.w[sp.train], small_dataset.y[sp.train], "rbf")
    m.initialize_from_physics(pitch=0.027)
    cfg = TrainConfig(
        max_iter=1, warm_start_points=[100, 200], warm_start_max_iter=4, progress=False
    )
    res = train_exact(m, cfg)
    # min_iter (15) > 4: no stage can stop early; both stages ran, then the full set.
    assert res.warm_start_iterations == 8 and res.iterations == 1
    assert m.train_z.shape[0] == 300  # the full training set is restored


@pytest.mark.parametrize(
    ("change", "expect"),
    [
        ({"lr": 0.0}, "train: lr must be positive"),
        ({"lr": float("nan")}, "train: lr must be positive"),
        ({"max_iter": 0}, "train: max_iter must be >= 1"),
        ({"max_iter": -1}, "train: max_iter must be a whole number >= 0"),
        ({"window": 0}, "train: window must be >= 1"),
        ({"tol": float("nan")}, "train: tol must be >= 0"),
        ({"checkpoint_every": -1}, "train: checkpoint_every \\(0: off\\) must be a whole number"),
        ({"warm_start_max_iter": -1}, "train: warm_start_max_iter must be a whole number"),
    ],
)
def test_settings_adam_cannot_run_with_are_one_line(change, expect):
    """lr=0 or max_iter=0 'trained' nothing and reported the untrained model's BFR; a
    negative lr was torch's traceback."""
    from dataclasses import replace

    from napas_gpt.gp.train import TrainConfig, check_train_config

    with pytest.raises(NapasError, match="^" + expect):
        check_train_config(replace(TrainConfig(), **change))
    check_train_config(TrainConfig())


def test_a_device_torch_does_not_know_is_one_line():
    from napas_gpt.gp.train import resolve_device

    with pytest.raises(NapasError, match="train.device='tpu' is not a torch device"):
        resolve_device("tpu")


def test_a_fractional_warm_start_size_is_one_line():
    from napas_gpt.gp.train import warm_start_stages

    with pytest.raises(NapasError, match="train.warm_start_points must be a non-negative integer"):
        warm_start_stages(50.5, 1000)


def test_a_step_into_a_non_pd_covariance_is_divergence_not_bad_data(tmp_path, small_dataset):
    """From iteration 1 on, a failed Cholesky is Adam's step (train.lr=1e3), reported as
    divergence with the last good state kept; at iteration 0 it is the data's."""
    sp = paper_split(small_dataset, n_train=100, seed=0)
    m = DisturbanceGP(small_dataset.w[sp.train], small_dataset.y[sp.train], "rbf")
    m.initialize_from_physics(pitch=0.027)
    calls = {"n": 0}
    orig = m.marginal_log_likelihood

    def breaks_at_third():
        calls["n"] += 1
        if calls["n"] >= 3:
            raise NapasError("covariance is not positive definite (mean diagonal nan)")
        return orig()

    m.marginal_log_likelihood = breaks_at_third
    ckpt = tmp_path / "model.pt"
    cfg = TrainConfig(max_iter=10, warm_start_points=0, progress=False, checkpoint_every=1)
    with pytest.raises(
        NapasError, match="training diverged: loss is nan at iteration 2.*smaller train.lr"
    ):
        train_exact(m, cfg, checkpoint_path=ckpt)
    m2, _ = load_checkpoint(ckpt)
    assert all(torch.isfinite(p).all() for p in m2.parameters())
    calls["n"] = 10  # broken from the start: the data's error, unchanged
    with pytest.raises(NapasError, match="covariance is not positive definite"):
        train_exact(m, cfg)
