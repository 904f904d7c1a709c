"""Tests of napas_gpt.gp.models: the exact GP's standardisation, posterior, likelihood and
physics initialisation, against the closed-form GP in float64 numpy and gpytorch's own
exact-GP machinery (``model.eval(); likelihood(model(z))`` and
:class:`~gpytorch.mlls.ExactMarginalLogLikelihood`).

Training and checkpoints: ``test_train.py``; the sparse models built from this one:
``test_sparse.py``.
"""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import KERNEL_NAMES
from napas_gpt.gp.models import DisturbanceGP

# Small dense ops: intra-op threads only add contention on a shared machine.
pytestmark = pytest.mark.usefixtures("single_thread")

DT = torch.float64
SCALE = np.array([0.026, 0.026, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
MEAN = np.array([0.012, -0.021, 1e-4, -2e-4, 1.5e-3, 1e-5, -1e-5, 2e-5])
PITCH = 0.027
NOISE = 0.04


def physical(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return MEAN + rng.uniform(-2.0, 2.0, (n, 8)) * SCALE


def dataset(n: int = 30, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A ripple in x and y, a pose-linear drift and noise (N)."""
    rng = np.random.default_rng(seed)
    w = physical(n, seed)
    y = (
        np.sin(2 * np.pi * w[:, 0] / PITCH) * np.cos(2 * np.pi * w[:, 1] / PITCH)
        + 3e4 * w[:, 2]
        + 2.0
        + 0.1 * rng.standard_normal(n)
    )
    return w, y


def hyper(kernel: str, seed: int = 1) -> dict:
    """Non-default hyperparameters (standardised units; period in m)."""
    rng = np.random.default_rng(seed)
    h = {"lengthscale": rng.uniform(0.4, 2.5, 8), "outputscale": 1.3}
    if kernel == "linear_rbf_periodic":
        h.update(period=PITCH, periodic_lengthscale=0.9)
    if kernel != "rbf":
        h.update(linear_variance=rng.uniform(0.1, 0.5, 2), linear_offset=rng.normal(0, 0.5, 2))
    return h


def model(kernel: str, w: np.ndarray, y: np.ndarray, h: dict, **kw) -> DisturbanceGP:
    m = DisturbanceGP(w, y, kernel, **kw)
    m.rbf.lengthscale = torch.as_tensor(h["lengthscale"], dtype=DT).reshape(1, 8)
    m.rbf.outputscale = h["outputscale"]
    if "period" in h:
        m.rbf.period_length = h["period"]
        m.rbf.periodic_lengthscale = h["periodic_lengthscale"]
    if m.linear is not None:
        m.linear.variance = torch.as_tensor(h["linear_variance"], dtype=DT).reshape(1, 2)
        with torch.no_grad():
            m.linear.offset.copy_(torch.as_tensor(h["linear_offset"]).reshape(1, 2))
    m.likelihood.noise = torch.tensor(NOISE, dtype=DT)  # a float would round through float32
    return m


def eq9(h: dict, w1: np.ndarray, w2: np.ndarray, mean: np.ndarray, scale: np.ndarray):
    """Paper eq. 9 in physical units (RBF lengthscales ``lambda * s``, the sine term on
    ``w - w'`` with the period in metres, the linear term on standardised x and y)."""
    d = w1[:, None, :] - w2[None, :, :]
    expo = -0.5 * np.sum((d / (h["lengthscale"] * scale)) ** 2, -1)
    if "period" in h:
        expo -= np.sum(np.sin(np.pi * d / h["period"]) ** 2, -1) / (
            2 * h["periodic_lengthscale"] ** 2
        )
    k = h["outputscale"] * np.exp(expo)
    if "linear_variance" in h:
        z1, z2 = (w1 - mean) / scale, (w2 - mean) / scale
        for v in (0, 1):
            c = h["linear_offset"][v]
            k = k + h["linear_variance"][v] * np.outer(z1[:, v] - c, z2[:, v] - c)
    return k


def closed_form(w: np.ndarray, y: np.ndarray, w_test: np.ndarray, h: dict):
    """``(alpha, mean, latent variance)`` of the exact GP in numpy, with the documented
    standardisation (column mean and sample std, target centred by its mean)."""
    mean, scale = w.mean(0), w.std(0, ddof=1)
    K = eq9(h, w, w, mean, scale) + NOISE * np.eye(len(w))
    ks = eq9(h, w_test, w, mean, scale)
    alpha = np.linalg.solve(K, y - y.mean())
    var = np.diag(eq9(h, w_test, w_test, mean, scale)) - np.einsum(
        "bi,bi->b", ks, np.linalg.solve(K, ks.T).T
    )
    return alpha, y.mean() + ks @ alpha, var


# ---------------------------------------------------------------------- standardisation
def test_standardisation_of_inputs_and_target():
    """``input_mean`` / ``input_scale`` are the column mean and sample std, a constant
    column gets scale 1 (no division by zero), the target is centred by its mean."""
    w, y = dataset()
    w[:, 7] = 3e-5  # a pose channel that never moved
    m = DisturbanceGP(w, y, "rbf")
    scale = w.std(0, ddof=1)
    scale[7] = 1.0
    np.testing.assert_allclose(m.input_mean.numpy(), w.mean(0), rtol=1e-13)
    np.testing.assert_allclose(m.input_scale.numpy(), scale, rtol=1e-12)
    assert float(m.output_mean) == pytest.approx(y.mean(), rel=1e-14)
    np.testing.assert_allclose(m.train_z.numpy(), (w - w.mean(0)) / scale, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.train_y_centered.numpy(), y - y.mean(), rtol=0, atol=1e-14)
    np.testing.assert_allclose(m.standardize(w[:3]).numpy(), m.train_z[:3].numpy(), atol=1e-15)
    assert np.isfinite(m.predict_mean(w[:5])).all()
    assert set(m.standardisation()) == {"input_mean", "input_scale", "output_mean", "kernel_name"}
    assert m.standardisation()["kernel_name"] == "rbf"


def test_periodic_kernel_gets_the_standardisation_scale():
    """The sine term's period stays in metres: the kernel sees the model's input scale."""
    w, y = dataset(seed=2)
    m = DisturbanceGP(w, y, "linear_rbf_periodic")
    np.testing.assert_array_equal(m.rbf.input_scale.reshape(-1).numpy(), m.input_scale.numpy())


def test_everything_is_float64():
    w, y = dataset()
    m = DisturbanceGP(w.astype(np.float32), y.astype(np.float32), "linear_rbf_periodic")
    floats = [
        (n, t) for n, t in [*m.named_parameters(), *m.named_buffers()] if t.is_floating_point()
    ]
    assert len(floats) > 10
    for name, t in floats:
        assert t.dtype == DT, name
    assert m.predict_mean(w[:4]).dtype == np.float64


# ---------------------------------------------------------------------- posterior
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_posterior_is_the_closed_form_gp(kernel):
    """Weights ``(K + s^2 I)^-1 (y - ybar)`` and the mean ``ybar + k* alpha`` equal the
    numpy closed form (kernel in physical units), also when predicting in small batches."""
    w, y = dataset(seed=3)
    h = hyper(kernel, seed=4)
    m = model(kernel, w, y, h)
    w_test = physical(23, seed=5)
    alpha, mean, _ = closed_form(w, y, w_test, h)
    np.testing.assert_allclose(m.posterior_weights().numpy(), alpha, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(m.predict_mean(w_test), mean, rtol=0, atol=1e-10)
    np.testing.assert_allclose(m.predict_mean(w_test, batch_size=5), mean, rtol=0, atol=1e-10)


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_gpytorch_prediction_is_the_closed_form_gp(kernel):
    """gpytorch's own exact-GP prediction of this model (``forward``, the likelihood and
    the training data it holds) has the closed-form mean and variance (+ noise), and its
    mean is :meth:`predict_mean` up to the centring."""
    w, y = dataset(seed=6)
    h = hyper(kernel, seed=7)
    m = model(kernel, w, y, h)
    w_test = physical(17, seed=8)
    _, mean, var = closed_form(w, y, w_test, h)
    m.eval()
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        pred = m.likelihood(m(m.standardize(w_test)))
    np.testing.assert_allclose(pred.mean.numpy() + y.mean(), mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pred.variance.numpy(), var + NOISE, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(m.predict_mean(w_test), pred.mean.numpy() + y.mean(), atol=1e-9)
    assert (var > 0.01).all()  # not a trivially noise-only variance


def test_interpolates_the_training_data_as_the_noise_vanishes():
    """With a tiny noise the posterior mean goes through the training targets (the
    un-centring is applied to the prediction, not forgotten)."""
    w, y = dataset(n=15, seed=9)
    m = model("rbf", w, y, hyper("rbf", seed=10), noise_lower_bound=1e-12)
    m.likelihood.noise = torch.tensor(1e-9, dtype=DT)
    np.testing.assert_allclose(m.predict_mean(w), y, rtol=0, atol=1e-5)


# ---------------------------------------------------------------------- likelihood
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_marginal_likelihood_value_and_gradient(kernel):
    """Value: ``log N(y - ybar | 0, K + s^2 I) / N`` (scipy); value and gradient in every
    hyperparameter, noise included: gpytorch's ExactMarginalLogLikelihood of the same
    model in training mode."""
    w, y = dataset(n=25, seed=11)
    h = hyper(kernel, seed=12)
    m = model(kernel, w, y, h)
    mean, scale = w.mean(0), w.std(0, ddof=1)
    cov = eq9(h, w, w, mean, scale) + NOISE * np.eye(len(w))
    expected = multivariate_normal(np.zeros(len(w)), cov).logpdf(y - y.mean()) / len(w)
    m.train()
    params = [p for _, p in m.named_parameters()]
    value = m.marginal_log_likelihood()
    grads = torch.autograd.grad(value, params)
    assert float(value.detach()) == pytest.approx(expected, rel=1e-10)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(m.likelihood, m)
    with gpytorch.settings.max_cholesky_size(10**6):
        ref = mll(m(m.train_z), m.train_targets)
    ref_grads = torch.autograd.grad(ref, params)
    assert float(ref.detach()) == pytest.approx(expected, rel=1e-10)
    for (name, _), g, g_ref in zip(m.named_parameters(), grads, ref_grads):
        torch.testing.assert_close(g, g_ref, rtol=1e-7, atol=1e-10, msg=name)


# ---------------------------------------------------------------------- initialisation
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_initialize_from_physics_sets_the_documented_values(kernel):
    """Period = pitch; x, y lengthscales 0.8 p (periodic) or p / 4 (plain RBF) in metres;
    pose lengthscales 3 (standardised); signal variance var(y); linear variance 0.1 var(y)
    with zero offset; noise ``noise_fraction`` var(y) (var: the sample variance)."""
    w, y = dataset(n=40, seed=13)
    m = DisturbanceGP(w, y, kernel)
    m.initialize_from_physics(pitch=0.03, noise_fraction=0.1)
    y_var = np.var(y, ddof=1)
    h = m.hyperparameters()
    xy = 0.8 * 0.03 if kernel == "linear_rbf_periodic" else 0.25 * 0.03
    np.testing.assert_allclose(h["rbf_lengthscale_physical"][:2], [xy, xy], rtol=1e-12)
    np.testing.assert_allclose(h["rbf_lengthscale_standardized"][2:], np.full(6, 3.0), rtol=1e-12)
    assert h["outputscale_N2"] == pytest.approx(y_var, rel=1e-12)
    # float64 all the way (gpytorch's setter would round a Python float through float32)
    assert h["noise_variance_N2"] == pytest.approx(0.1 * y_var, rel=1e-12)
    if kernel == "linear_rbf_periodic":
        assert h["period_m"] == pytest.approx(0.03, rel=1e-12)
        assert h["periodic_lengthscale"] == pytest.approx(1.0, rel=1e-12)
    else:
        assert "period_m" not in h
    if kernel != "rbf":
        np.testing.assert_allclose(h["linear_variance_standardized"], [0.1 * y_var] * 2, rtol=1e-12)
        assert h["linear_offset_standardized"] == [0.0, 0.0]


def test_initial_noise_respects_the_lower_bound():
    """A ``noise_fraction`` far below the bound gives twice the bound, not the bound (a
    start on the constraint's edge would not move)."""
    w, y = dataset(seed=14)
    m = DisturbanceGP(w, y, "rbf", noise_lower_bound=1e-2)
    m.initialize_from_physics(pitch=PITCH, noise_fraction=1e-9)
    bound = m.likelihood.noise_covar.raw_noise_constraint.lower_bound.item()
    assert bound == pytest.approx(1e-2, rel=1e-7)  # gpytorch stores a float bound in float32
    assert float(m.noise_variance().detach()) == pytest.approx(2 * bound, rel=1e-12)


@pytest.mark.parametrize("pitch", [0.0, -0.027, float("nan"), float("inf")])
def test_bad_pitch_is_refused(pitch):
    w, y = dataset()
    m = DisturbanceGP(w, y, "rbf")
    with pytest.raises(NapasError, match="pitch estimate must be a positive length in m"):
        m.initialize_from_physics(pitch=pitch)


# ---------------------------------------------------------------------- bad input
def test_bad_training_data_and_inputs():
    w, y = dataset(n=6)
    with pytest.raises(NapasError, match="training inputs have 6 rows but targets 5"):
        DisturbanceGP(w, y[:5])
    with pytest.raises(NapasError, match="need at least 2 training points"):
        DisturbanceGP(w[:1], y[:1])
    m = DisturbanceGP(w, y, "rbf")
    for bad in (np.zeros(8), np.zeros((3, 7))):
        with pytest.raises(NapasError, match="inputs must be B x 8"):
            m.predict_mean(bad)
