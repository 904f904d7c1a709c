"""One training run, as the Hydra entry point ``scripts/train.py`` performs it.

data -> paper split -> pitch from the spatial FFT -> physics initialisation -> Adam on the
exact marginal likelihood -> BFR on the held-out repetition -> ``metrics.json`` +
``model.pt`` in the run directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from napas_gpt.data.dataset import GridDataset, paper_split
from napas_gpt.data.source import dataset_from_config
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.errors import NapasError
from napas_gpt.gp.kernels import count_hyperparameters
from napas_gpt.gp.metrics import best_fit_ratio, bfr_ceiling
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.train import TrainConfig, train_exact
from napas_gpt.io import atomic_write_json


def noise_std_from_repetitions(ds: GridDataset) -> float:
    """Noise std estimated from repeated grids, valid on measured data too:
    y_a - y_b at the same grid point has variance 2 sigma_e^2 (plus pose-driven change,
    so this is an upper bound on the pure measurement noise)."""
    from napas_gpt.twin.grid import repeat_deviation

    exps = ds.experiments.tolist()
    if len(exps) < 2:
        return float("nan")
    # MAD of a difference of two N(0, s^2) is 2 s / sqrt(pi)
    mads = [repeat_deviation(ds, a, b) for a, b in zip(exps[:-1], exps[1:])]
    return float(np.mean(mads) * np.sqrt(np.pi) / 2.0)


def train_config(cfg: DictConfig) -> TrainConfig:
    known = set(TrainConfig.__dataclass_fields__)
    raw = OmegaConf.to_container(cfg.train, resolve=True)
    unknown = set(raw) - known
    if unknown:
        raise NapasError(f"train: unknown key(s) {', '.join(sorted(unknown))}")
    return TrainConfig(**raw)


def run_training(cfg: DictConfig, out_dir: str | Path) -> dict[str, Any]:
    """Train one model as configured; write metrics.json and model.pt into ``out_dir``."""
    out_dir = Path(out_dir)
    model_kind = cfg.model.name
    if model_kind != "exact":
        from napas_gpt.gp.sparse_experiment import run_sparse  # noqa: PLC0415

        return run_sparse(cfg, out_dir)
    ds = dataset_from_config(cfg)
    split = paper_split(
        ds,
        n_train=int(cfg.data.n_train),
        val_experiment=cfg.data.val_experiment,
        seed=int(cfg.data.seed),
    )
    train_ds = ds.subset(np.isin(ds.experiment, split.train_experiments))
    pitch = estimate_pitch(train_ds)
    model = DisturbanceGP(ds.w[split.train], ds.y[split.train], str(cfg.kernel.name))
    model.initialize_from_physics(pitch=pitch)
    tcfg = train_config(cfg)
    extra = {"config": OmegaConf.to_container(cfg, resolve=True), "dataset_sha256": ds.sha256()}
    result = train_exact(model, tcfg, checkpoint_path=out_dir / "model.pt", extra=extra)
    model.cpu()
    y_val = ds.y[split.val]
    pred = model.predict_mean(ds.w[split.val])
    noise = noise_std_from_repetitions(ds)
    metrics: dict[str, Any] = {
        "kernel": str(cfg.kernel.name),
        "model": model_kind,
        "n_train": int(len(split.train)),
        "n_val": int(len(split.val)),
        "n_hyper": count_hyperparameters(model),
        "bfr_val": best_fit_ratio(y_val, pred),
        "bfr_ceiling": bfr_ceiling(y_val, noise),
        "noise_std_from_repetitions": noise,
        "rmse_val": float(np.sqrt(np.mean((y_val - pred) ** 2))),
        "y_std_val": float(np.std(y_val)),
        "nll": result.nll,
        "fit_seconds": result.fit_seconds,
        "iterations": result.iterations,
        "warm_start_iterations": result.warm_start_iterations,
        "converged": result.converged,
        "pitch_fft_m": pitch,
        "val_experiment": split.val_experiment,
        "dataset": ds.source,
        "dataset_sha256": ds.sha256(),
        "hyperparameters": model.hyperparameters(),
        "num_inducing": None,
        "selection": None,
    }
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics
