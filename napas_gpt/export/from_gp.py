"""From a trained GP to a :class:`~napas_gpt.export.spec.PredictorSpec`.

The GP stage hands over plain numbers (:class:`~napas_gpt.gp.posterior.PosteriorMean`);
this module adds what only the deployment needs -- the out-of-domain box, the output
bound, the metadata -- and refuses models that were never trained. The exporters depend
on the GP package, never the other way round.
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import numpy as np
import torch

from napas_gpt import __version__
from napas_gpt.data.statistics import CLAMP_FACTOR, output_bound, training_domain
from napas_gpt.errors import NapasError
from napas_gpt.export.spec import LINEAR_DIMS, PredictorSpec
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.posterior import PosteriorFields, PosteriorMean
from napas_gpt.gp.sparse import check_finite_params
from napas_gpt.io import json_safe, now_utc

__all__ = ["check_spec_trained", "spec_from_exact", "spec_from_posterior"]

_GPYTORCH_DEFAULT = math.log(2.0)  # softplus(0): every positive hyperparameter's initial value


def spec_from_posterior(
    post: PosteriorMean,
    *,
    domain_low: np.ndarray,
    domain_high: np.ndarray,
    clamp: float,
    model: str = "sr",
    metadata: dict[str, Any] | None = None,
    std_threshold: float | None = None,
) -> PredictorSpec:
    """The spec of ``post``: ``output_mean + sum_m weights_m k(z(w), Z_m)`` (eq. 9 kernel).

    ``domain_low`` / ``domain_high``: physical box (see
    :func:`~napas_gpt.data.statistics.training_domain`); ``clamp``: ``|output|`` bound (N).
    The metadata starts with ``model``, ``kernel``, ``num_inducing`` and
    ``hyperparameters``; ``metadata`` is merged over it. A ``post`` carrying a variance
    matrix is exported with it, which needs ``std_threshold`` (N).

    Raises:
        NapasError: a linear term on other inputs than (0, 1), a variance matrix without
            ``std_threshold``, or a value the spec refuses.
    """
    if post.linear_variance is not None and tuple(post.linear_dims) != tuple(LINEAR_DIMS):
        raise NapasError(
            f"linear kernel acts on dims {post.linear_dims}, the spec expects {LINEAR_DIMS}"
        )
    if post.variance_matrix is not None and std_threshold is None:
        raise NapasError("a predictor with a variance matrix needs a std_threshold (N)")
    md: dict[str, Any] = {
        "model": model,
        "kernel": post.kernel,
        "num_inducing": post.n_inducing,
        "hyperparameters": post.hyperparameters,
    }
    md.update(metadata or {})
    return PredictorSpec(
        **{f.name: getattr(post, f.name) for f in fields(PosteriorFields)},
        domain_low=domain_low,
        domain_high=domain_high,
        clamp=float(clamp),
        std_threshold=None if post.variance_matrix is None else float(std_threshold),
        metadata=md,
    )


def check_spec_trained(spec: PredictorSpec, source: str = "predictor spec") -> None:
    """Refuse a spec whose kernel hyperparameters are all still at gpytorch's initial value.

    ``softplus(0) = ln 2`` for the outputscale, every RBF lengthscale (and the period):
    no fitted model lands exactly there, an exported untrained model does.
    """
    values = [spec.outputscale, *spec.rbf_lengthscale.tolist()]
    if spec.has_periodic:
        assert spec.period is not None
        values.append(spec.period)
    if np.allclose(values, _GPYTORCH_DEFAULT, rtol=1e-12, atol=0.0):
        raise NapasError(
            f"{source}: the kernel hyperparameters are still at the gpytorch defaults"
            " (outputscale = lengthscales = ln 2): the model was never trained"
        )


def _check_exact_model(model: DisturbanceGP, source: str) -> None:
    check_finite_params(model, source)
    params = [p for p in model.parameters() if p.requires_grad]
    if params and all(bool((p == 0).all()) for p in params):
        raise NapasError(
            f"{source}: every hyperparameter is at its gpytorch default (raw value 0):"
            " the model was never trained"
        )


def spec_from_exact(
    model: Any,
    clamp: float | None = None,
    *,
    clamp_factor: float = CLAMP_FACTOR,
    domain_low: np.ndarray | None = None,
    domain_high: np.ndarray | None = None,
    metadata: dict[str, Any] | None = None,
    source: str = "exact model",
) -> PredictorSpec:
    """The :class:`PredictorSpec` of an exact :class:`~napas_gpt.gp.models.DisturbanceGP`.

    Inducing points are all N standardised training inputs and the weights are
    ``alpha = (K + s^2 I)^-1 (y - output_mean)`` (:meth:`DisturbanceGP.posterior_weights`),
    so the exported mean is the exact posterior mean (an O(N) predictor: prefer an SR spec
    for real-time use). ``clamp`` defaults to ``clamp_factor * max |y_train|``
    (:func:`~napas_gpt.data.statistics.output_bound`); the domain box to the training
    inputs' min / max widened by a quarter lengthscale
    (:func:`~napas_gpt.data.statistics.training_domain`, physical units).

    Raises:
        NapasError: non-finite or untrained (gpytorch-default) hyperparameters, or a
            kernel the spec cannot express.
    """
    if not isinstance(model, DisturbanceGP):
        raise NapasError(f"{source}: expected a DisturbanceGP, got {type(model).__name__}")
    _check_exact_model(model, source)
    try:
        post = model.posterior_mean()
    except NapasError as err:
        raise NapasError(f"{source}: {err}") from None
    with torch.no_grad():
        train_w = (model.train_z * model.input_scale + model.input_mean).cpu().numpy()
        train_y = (model.train_y_centered + model.output_mean).cpu().numpy()
    if clamp is None:
        clamp = output_bound(train_y, clamp_factor)
    box = training_domain(train_w, post.rbf_lengthscale_physical)
    md = {"package_version": __version__, "created": now_utc(), **json_safe(metadata or {})}
    spec = spec_from_posterior(
        post,
        domain_low=box[0] if domain_low is None else domain_low,
        domain_high=box[1] if domain_high is None else domain_high,
        clamp=float(clamp),
        model="exact",
        metadata=md,
    )
    check_spec_trained(spec, source)
    return spec
