"""One training run (``model=exact``, ``model=sr`` or ``model=sgpr``), as ``scripts/train.py``
performs it through :func:`napas_gpt.export.training_run.train_and_export`.

data -> paper split -> pitch from the spatial FFT -> physics initialisation -> Adam on the
exact marginal likelihood (or the exact model of ``model.exact_checkpoint``) -> for the
sparse models: inducing points (``model.selection``) -> SR / SGPR -> BFR on the held-out
repetition. The exact model's checkpoint (``model.pt``, or ``exact_model.pt`` next to a
sparse run) is written here; :func:`run_training` returns the metrics and, for a sparse
model, its posterior mean in plain arrays (:class:`~napas_gpt.gp.posterior.PosteriorMean`),
which the export stage turns into ``predictor_spec.pt`` before ``metrics.json`` is written
last. This module never imports the exporters or the twin: the dataset comes in. The
sparse models' options are those of :class:`~napas_gpt.gp.config.ModelConfig`; an SGPR is
exported as the SR mean with its learned points and hyperparameters (the same mean).

**Selection split.** ``random_best_of`` ranks candidate subsets by their BFR, so it needs
data that is neither the held-out validation repetition (else the reported BFR would have
been selected on) nor the training subset (on which every SR fit looks good): up to
``model.selection_points`` of the training repetitions' points left over beyond
``data.n_train``, drawn with seed ``data.seed + 1``. The other methods only report their
score on it.

**Timings.** ``selection_seconds``: choosing the points; ``fit_seconds``: building the
sparse predictor from the exact model (selection + any hyperparameter / SGPR training +
the weight solve), or the exact training; ``exact_fit_seconds``: the exact training of a
sparse run (``null`` when loaded).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from napas_gpt.data.dataset import GridDataset, Split, paper_split
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.data.statistics import noise_std_from_repetitions
from napas_gpt.errors import NapasError
from napas_gpt.gp.config import ModelConfig, model_config, train_config
from napas_gpt.gp.kernels import count_hyperparameters
from napas_gpt.gp.metrics import best_fit_ratio, bfr_ceiling
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.posterior import PosteriorMean
from napas_gpt.gp.selection import select_inducing
from napas_gpt.gp.sparse import SparseGPR, SubsetOfRegressors, fit_sgpr, fit_sr_hyperparameters
from napas_gpt.gp.train import (
    INIT_METHODS,
    TrainResult,
    load_checkpoint,
    resolve_device,
    train_exact,
)

__all__ = ["TrainingRun", "initialize_model", "run_training", "selection_split", "sparse_points"]


@dataclass
class TrainingRun:
    """What :func:`run_training` found: ``metrics`` (the ``metrics.json`` contents, not yet
    written), the checked ``model`` configuration, the training split ``train_w`` /
    ``train_y`` and validation inputs ``w_val`` (physical units); for a sparse model also
    ``posterior`` (the SR mean to export) and ``exact`` (the exact mean, for comparison)."""

    metrics: dict[str, Any]
    model: ModelConfig
    train_w: np.ndarray
    train_y: np.ndarray
    w_val: np.ndarray
    posterior: PosteriorMean | None = None
    exact: PosteriorMean | None = None


def selection_split(ds: GridDataset, split: Split, n_points: int, *, seed: int) -> np.ndarray:
    """Indices of up to ``n_points`` training-repetition points outside ``split.train``
    (never the validation repetition), drawn at random with ``seed``; sorted."""
    pool = np.nonzero(np.isin(ds.experiment, split.train_experiments))[0]
    pool = np.setdiff1d(pool, split.train)
    if n_points <= 0 or len(pool) == 0:
        return np.empty(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(pool, size=min(int(n_points), len(pool)), replace=False))


def _split(cfg: DictConfig, ds: GridDataset) -> Split:
    return paper_split(
        ds,
        n_train=int(cfg.data.n_train),
        val_experiment=cfg.data.val_experiment,
        seed=int(cfg.data.seed),
    )


def initialize_model(model: DisturbanceGP, init: str, train_ds: GridDataset) -> float | None:
    """Start ``model`` as ``train.init`` says; returns the FFT pitch [m] (None: no FFT).

    ``physics``: period and lengthscales from the spatial FFT of ``train_ds`` (the training
    repetitions); ``default``: the parameters as constructed (gpytorch's defaults).
    """
    if init not in INIT_METHODS:
        raise NapasError(f"train.init={init!r}; valid: {', '.join(INIT_METHODS)}")
    if init == "default":
        return None
    pitch = estimate_pitch(train_ds)
    model.initialize_from_physics(pitch=pitch)
    return pitch


def _train_here(
    cfg: DictConfig, ds: GridDataset, split: Split, path: Path
) -> tuple[DisturbanceGP, TrainResult, float | None]:
    """Exact model started as ``train.init`` says, trained on ``split.train``; checkpoint at
    ``path``. Returns (model on the CPU, training result, FFT pitch estimate in m or None)."""
    tc = train_config(cfg)
    train_ds = ds.subset(np.isin(ds.experiment, split.train_experiments))
    model = DisturbanceGP(ds.w[split.train], ds.y[split.train], str(cfg.kernel.name))
    pitch = initialize_model(model, tc.init, train_ds)
    extra = {"config": OmegaConf.to_container(cfg, resolve=True), "dataset_sha256": ds.sha256()}
    result = train_exact(model, tc, checkpoint_path=path, extra=extra)
    model.cpu()
    return model, result, pitch


def _loaded_exact(checkpoint: str, kernel: str, train_w: np.ndarray) -> DisturbanceGP:
    """The exact model of ``model.exact_checkpoint``, checked against this run's split."""
    model, _ = load_checkpoint(Path(str(checkpoint)).expanduser())
    w_ck = (model.train_z * model.input_scale + model.input_mean).detach().numpy()
    same = w_ck.shape == train_w.shape and np.allclose(w_ck, train_w, rtol=0, atol=1e-12)
    if not same:
        raise NapasError(
            f"model.exact_checkpoint={checkpoint} was trained on different data "
            f"({w_ck.shape[0]} points) than this run's training split ({train_w.shape[0]})"
        )
    if model.kernel_name != kernel:
        raise NapasError(
            f"model.exact_checkpoint={checkpoint} has kernel {model.kernel_name}, "
            f"the run asks for kernel={kernel}"
        )
    return model


def _common_metrics(
    cfg: DictConfig, ds: GridDataset, split: Split, y_val: np.ndarray, pred: np.ndarray
) -> dict[str, Any]:
    """The metrics every run reports, exact or sparse."""
    noise = noise_std_from_repetitions(ds)
    return {
        "kernel": str(cfg.kernel.name),
        "n_train": int(len(split.train)),
        "n_val": int(len(split.val)),
        "bfr_val": best_fit_ratio(y_val, pred),
        "bfr_ceiling": bfr_ceiling(y_val, noise),
        "noise_std_from_repetitions": noise,
        "rmse_val": float(np.sqrt(np.mean((y_val - pred) ** 2))),
        "y_std_val": float(np.std(y_val)),
        "val_experiment": split.val_experiment,
        "dataset": ds.source,
        "dataset_sha256": ds.sha256(),
    }


def run_training(cfg: DictConfig, out_dir: str | Path, dataset: GridDataset) -> TrainingRun:
    """Train the model ``cfg.model`` asks for on ``dataset``; checkpoints go to ``out_dir``.

    Raises:
        NapasError: bad configuration (unknown keys, a sparse model without a selection
            method or size, a selection split that ``random_best_of`` needs but cannot
            have), or an exact checkpoint of other data or another kernel.
    """
    out_dir = Path(out_dir)
    mc = model_config(cfg)
    if mc.name == "exact":
        return _run_exact(cfg, out_dir, dataset, mc)
    return _run_sparse(cfg, out_dir, dataset, mc)


def _run_exact(cfg: DictConfig, out_dir: Path, ds: GridDataset, mc: ModelConfig) -> TrainingRun:
    split = _split(cfg, ds)
    model, result, pitch = _train_here(cfg, ds, split, out_dir / "model.pt")
    w_val, y_val = ds.w[split.val], ds.y[split.val]
    metrics = {
        **_common_metrics(cfg, ds, split, y_val, model.predict_mean(w_val)),
        "model": "exact",
        "n_hyper": count_hyperparameters(model),
        "nll": result.nll,
        "fit_seconds": result.fit_seconds,
        "iterations": result.iterations,
        "warm_start_iterations": result.warm_start_iterations,
        "converged": result.converged,
        "pitch_fft_m": pitch,
        "init": train_config(cfg).init,
        "hyperparameters": model.hyperparameters(),
        "num_inducing": None,
        "selection": None,
    }
    return TrainingRun(metrics, mc, ds.w[split.train], ds.y[split.train], w_val)


def _sparse_model(
    mc: ModelConfig, exact: DisturbanceGP, sel: Any, progress: bool
) -> tuple[SubsetOfRegressors, SparseGPR | None, list[float], float]:
    """(SR predictor, the SGPR it came from or None, loss history, -loss) from the points."""
    if mc.name == "sgpr":
        if sel.sgpr is not None:
            sgpr = sel.sgpr
            history = list(sel.info.get("bound_history", []))
        else:
            sgpr = SparseGPR.from_exact(exact, sel.points)
            torch.manual_seed(int(mc.seed))
            history, _ = fit_sgpr(sgpr, int(mc.sgpr_iter), float(mc.lr), progress=progress)
        sr = sgpr.to_subset_of_regressors()
        with torch.no_grad():
            nll = float(-sgpr.collapsed_bound())
        sgpr.eval()
        return sr, sgpr, history, nll
    sr = SubsetOfRegressors.from_exact(exact, sel.points)
    history: list[float] = []
    if mc.train_hypers:
        history = fit_sr_hyperparameters(sr, int(mc.sr_iter), float(mc.sr_lr), progress=progress)
    with torch.no_grad():
        nll = float(-sr.marginal_log_likelihood())
    return sr, None, history, nll


def sparse_points(
    ds: GridDataset, split: Split, n_points: int, exclude: np.ndarray, *, seed: int
) -> np.ndarray:
    """``split.train`` and up to ``n_points - len(split.train)`` more training-repetition
    points outside ``exclude`` (the selection split), drawn with ``seed``; sorted."""
    if n_points < 1:
        raise NapasError(f"model.sparse_points must be >= 1, got {n_points}")
    pool = np.nonzero(np.isin(ds.experiment, split.train_experiments))[0]
    pool = np.setdiff1d(np.setdiff1d(pool, split.train), exclude)
    extra = max(0, min(int(n_points) - len(split.train), len(pool)))
    rng = np.random.default_rng(seed)
    return np.sort(np.concatenate([split.train, rng.choice(pool, size=extra, replace=False)]))


def _sparse_base(
    exact: DisturbanceGP, ds: GridDataset, idx: np.ndarray | None, device: torch.device
) -> DisturbanceGP:
    """The exact model's hyperparameters and standardisation on the sparse model's points
    ``idx`` (None: its own), on ``device``; ``exact`` itself is not changed."""
    base = exact if idx is None else copy.deepcopy(exact)
    if idx is not None:
        y = torch.as_tensor(ds.y[idx], dtype=exact.output_mean.dtype) - exact.output_mean
        base.set_train_data(base.standardize(ds.w[idx]), y, strict=False)
    return base.to(device)


def _selection_data(
    cfg: DictConfig, ds: GridDataset, split: Split, mc: ModelConfig
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The selection split (module docstring): its indices, inputs and targets (None with
    fewer than 2 points, which ``random_best_of`` refuses)."""
    sel_idx = selection_split(ds, split, int(mc.selection_points), seed=int(cfg.data.seed) + 1)
    if mc.selection == "random_best_of" and int(mc.selection_points) < 2:
        raise NapasError(
            "model.selection=random_best_of scores its subsets on a selection split: "
            f"model.selection_points must be >= 2, got {mc.selection_points}"
        )
    if mc.selection == "random_best_of" and len(sel_idx) < 2:
        raise NapasError(
            "model.selection=random_best_of needs a selection split, but the training "
            f"repetitions have no points left beyond data.n_train={cfg.data.n_train}; "
            "lower data.n_train or use another selection"
        )
    if len(sel_idx) < 2:
        return sel_idx, None, None
    return sel_idx, ds.w[sel_idx], ds.y[sel_idx]


def _exact_for_sparse(
    cfg: DictConfig, ds: GridDataset, split: Split, mc: ModelConfig, out_dir: Path
) -> tuple[DisturbanceGP, float | None, float, str]:
    """The exact model a sparse run starts from, in eval mode (``model.exact_checkpoint``,
    else trained here into ``exact_model.pt``), its training seconds (None when loaded),
    negative log marginal likelihood and source."""
    if mc.exact_checkpoint:
        exact = _loaded_exact(mc.exact_checkpoint, str(cfg.kernel.name), ds.w[split.train])
        exact.eval()
        with torch.no_grad():
            return exact, None, float(-exact.marginal_log_likelihood()), str(mc.exact_checkpoint)
    path = out_dir / "exact_model.pt"
    exact, result, _ = _train_here(cfg, ds, split, path)
    exact.eval()
    return exact, result.fit_seconds, result.nll, str(path)


def _run_sparse(cfg: DictConfig, out_dir: Path, ds: GridDataset, mc: ModelConfig) -> TrainingRun:
    split = _split(cfg, ds)
    sel_idx, sel_w, sel_y = _selection_data(cfg, ds, split, mc)
    train_w, train_y = ds.w[split.train], ds.y[split.train]
    exact, exact_fit_s, exact_nll, exact_source = _exact_for_sparse(cfg, ds, split, mc, out_dir)
    progress = bool(cfg.train.get("progress", True))
    M, method = int(mc.num_inducing), str(mc.selection)
    sp_idx = None
    if mc.sparse_points is not None:
        sp_idx = sparse_points(
            ds, split, int(mc.sparse_points), sel_idx, seed=int(cfg.data.seed) + 2
        )
    base = _sparse_base(exact, ds, sp_idx, resolve_device(train_config(cfg).device))

    t_fit = time.perf_counter()
    sel = select_inducing(
        method,
        base,
        M,
        seed=int(mc.seed),
        selection_w=sel_w,
        selection_y=sel_y,
        n_candidates=int(mc.n_candidates),
        progress=progress,
        top_k=int(mc.top_k),
        sgpr_iter=int(mc.sgpr_iter),
        sgpr_lr=float(mc.lr),
        sgpr_init=str(mc.sgpr_init),
    )
    sr, sgpr, sparse_history, nll = _sparse_model(mc, base, sel, progress)
    posterior = sr.posterior_mean()
    fit_seconds = time.perf_counter() - t_fit
    w_val, y_val = ds.w[split.val], ds.y[split.val]
    companion = _companion_metrics(mc, base, sel, w_val, y_val)
    pred = sr.predict(w_val)
    pred_exact = exact.predict_mean(w_val)
    bfr_sel = None if sel_w is None else best_fit_ratio(sel_y, sr.predict(sel_w))
    metrics: dict[str, Any] = {
        **_common_metrics(cfg, ds, split, y_val, pred),
        "model": mc.name,
        "n_selection_split": int(len(sel_idx)),
        "n_train_sparse": int(base.train_z.shape[0]),
        # Kernel + noise hyperparameters (as for the exact model); SGPR also learns the
        # inducing locations, counted separately.
        "n_hyper": count_hyperparameters(sr),
        "n_inducing_parameters": 0 if sgpr is None else int(sgpr.inducing_z.numel()),
        "bfr_exact": best_fit_ratio(y_val, pred_exact),
        "bfr_selection_split": bfr_sel,
        "max_abs_diff_to_exact_val": float(np.max(np.abs(pred - pred_exact))),
        "nll": nll,
        "nll_exact": exact_nll,
        "fit_seconds": fit_seconds,
        "exact_fit_seconds": exact_fit_s,
        "exact_checkpoint": exact_source,
        "num_inducing": M,
        "selection": method,
        "selection_seconds": sel.seconds,
        "selection_score": sel.score,
        "selection_info": {k: v for k, v in sel.info.items() if k != "bound_history"},
        "train_hypers": bool(mc.train_hypers) if mc.name == "sr" else True,
        "sparse_loss_history": sparse_history,
        "hyperparameters": posterior.hyperparameters,
        "hyperparameters_exact": exact.hyperparameters(),
        **companion,
    }
    if sp_idx is not None:  # the exported domain box and clamp cover every point used
        train_w, train_y = ds.w[sp_idx], ds.y[sp_idx]
    return TrainingRun(
        metrics, mc, train_w, train_y, w_val, posterior=posterior, exact=exact.posterior_mean()
    )


def _companion_metrics(
    mc: ModelConfig, base: DisturbanceGP, sel: Any, w_val: np.ndarray, y_val: np.ndarray
) -> dict[str, Any]:
    """With SGPR-optimised points, the held-out BFR of the other predictor on them, for one
    price: ``bfr_sgpr`` (SGPR's own mean) in an SR run, ``bfr_sr_exact_hypers`` (SR with
    the exact model's hyperparameters) in an SGPR run, and the seconds it took."""
    if sel.sgpr is None:
        return {}
    t0 = time.perf_counter()
    if mc.name == "sr":
        key, other = "bfr_sgpr", sel.sgpr.to_subset_of_regressors()
    else:
        key, other = "bfr_sr_exact_hypers", SubsetOfRegressors.from_exact(base, sel.points)
    bfr = best_fit_ratio(y_val, other.predict(w_val))
    return {key: bfr, f"{key}_seconds": time.perf_counter() - t0}
