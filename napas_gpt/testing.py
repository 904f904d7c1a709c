"""Helpers that only tests and benchmarks need (never imported by the library).

Nothing in the library imports this module; it may import every stage.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from napas_gpt.data.dataset import GridDataset, Split, paper_split
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.data.statistics import training_domain
from napas_gpt.export import PredictorSpec, save_torch_export, save_torchscript
from napas_gpt.export.from_gp import spec_from_posterior
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.sparse import SubsetOfRegressors
from napas_gpt.gp.train import TrainConfig, train_exact
from napas_gpt.sim.trajectory import Trajectory, xy_path
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import Twin, build_twin


def small_twin_split(
    step: float = 0.008, repetitions: int = 3, n_train: int = 200, seed: int = 0
) -> tuple[GridDataset, Split]:
    """A coarse twin grid (``conf/twin/napas.yaml``; 0.008 m: 12 x 12 points per
    repetition) and its paper split with ``n_train`` training points."""
    twin = build_twin(twin_config())
    ds = grid_experiment(twin, GridSpec(step=step, repetitions=repetitions), seed=seed)
    return ds, paper_split(ds, n_train=n_train, seed=seed)


def quick_exact_model(
    ds: GridDataset, split: Split, kernel: str = "linear_rbf_periodic", iters: int = 15
) -> DisturbanceGP:
    """An exact GP on ``split.train``: physics initialisation, then ``iters`` Adam steps
    (sensible, not optimal, hyperparameters), in eval mode."""
    model = DisturbanceGP(ds.w[split.train], ds.y[split.train], kernel)
    model.initialize_from_physics(pitch=estimate_pitch(ds))
    cfg = TrainConfig(max_iter=iters, min_iter=iters, warm_start_points=0, progress=False)
    train_exact(model, cfg)
    model.eval()
    return model


def max_rel_error(a: np.ndarray, b: np.ndarray) -> float:
    """``max |a - b| / max |b|`` (normwise relative error)."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def quick_predictor(
    twin: Twin,
    path: str | Path,
    *,
    step: float = 0.004,
    repetitions: int = 3,
    num_points: int = 800,
    num_inducing: int = 200,
    kernel: str = "linear_rbf_periodic",
    adam_steps: int = 40,
    seed: int = 0,
) -> Path:
    """A small exported predictor (TorchScript ``.pt`` or ``.pt2``) for tests and benchmarks.

    A coarse twin grid (``step``, ``repetitions``), an exact GP on ``num_points`` of it
    (physics initialisation, ``adam_steps`` Adam steps on the marginal likelihood), then the
    Subset-of-Regressors mean on ``num_inducing`` random training points, exported through
    :mod:`napas_gpt.export`. Not the paper's model (use the main job for that).
    """
    ds = grid_experiment(twin, GridSpec(step=step, repetitions=repetitions), seed=seed)
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(ds.y), size=min(num_points, len(ds.y)), replace=False))
    model = DisturbanceGP(ds.w[idx], ds.y[idx], kernel)
    pitch = 0.027
    effect = twin.effects.get("magnet_pitch_ripple")
    if effect is not None and hasattr(effect, "pitch"):
        pitch = float(effect.pitch)
    model.initialize_from_physics(pitch=pitch)
    if adam_steps > 0:
        cfg = TrainConfig(
            lr=0.05, max_iter=adam_steps, min_iter=adam_steps, seed=seed, warm_start_points=0
        )
        train_exact(model, replace(cfg, progress=False))
    model.eval()
    inducing = rng.choice(len(idx), size=min(num_inducing, len(idx)), replace=False)
    sr = SubsetOfRegressors.from_exact(model, model.train_z[torch.as_tensor(inducing)])
    box = training_domain(ds.w, np.asarray(model.hyperparameters()["rbf_lengthscale_physical"]))
    spec = spec_from_posterior(
        sr.posterior_mean(),
        domain_low=box[0],
        domain_high=box[1],
        clamp=5.0 * float(np.abs(ds.y).max()),
        metadata={"model": "sr", "note": "napas_gpt.testing.quick_predictor"},
    )
    path = Path(path)
    if path.suffix == ".pt2":
        return save_torch_export(spec, path)
    return save_torchscript(spec, path)


def carrier_spec(compensation: Any = None) -> PredictorSpec:
    """A one-point GP spec (prediction 0 N) that only carries ``compensation`` into an
    export (a compensation is under test, not the GP)."""
    return PredictorSpec(
        kernel="rbf",
        input_mean=np.zeros(8),
        input_scale=np.ones(8),
        output_mean=0.0,
        inducing=np.zeros((1, 8)),
        weights=np.zeros(1),
        outputscale=1.0,
        rbf_lengthscale=np.ones(8),
        domain_low=np.full(8, -1.0),
        domain_high=np.full(8, 1.0),
        clamp=1.0,
        compensation=compensation,
        metadata={"model": "placeholder (compensation carrier)"},
    )


def term_coefficient(terms: Sequence[Any], axis: str, monomial: Mapping[str, int]) -> float:
    """The summed coefficient of the compensation ``terms`` on ``axis`` with ``monomial``
    (:class:`~napas_gpt.export.compensation.CompensationTerm`), 0 if none."""
    return sum(t.coefficient for t in terms if t.axis == axis and t.monomial == monomial)


def validation_move(waypoints: Any, ts: float, **kw: Any) -> Trajectory:
    """:func:`~napas_gpt.sim.trajectory.xy_path` at the validation scans' limits: 50 mm/s,
    0.5 m/s^2, 10 m/s^3 and 500 m/s^4 along the path (``kw``: its keyword arguments)."""
    return xy_path(waypoints, 0.05, 0.5, 10.0, 500.0, ts, **kw)
