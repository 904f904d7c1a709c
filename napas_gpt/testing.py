"""Helpers that only tests and benchmarks need (never imported by the library).

Each engineer's helpers sit in their own block below.
"""

from __future__ import annotations

# ---------------------------------------------------------------------- gp / export / data
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from napas_gpt.data.dataset import GridDataset, Split, paper_split
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.train import TrainConfig, train_exact
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin

ROOT = Path(__file__).resolve().parents[1]


def small_twin_split(
    step: float = 0.008, repetitions: int = 3, n_train: int = 200, seed: int = 0
) -> tuple[GridDataset, Split]:
    """A coarse twin grid (``conf/twin/napas.yaml``; 0.008 m: 12 x 12 points per
    repetition) and its paper split with ``n_train`` training points."""
    twin = build_twin(OmegaConf.load(ROOT / "conf" / "twin" / "napas.yaml"))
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


# ---------------------------------------------------------------------- (other packages)
