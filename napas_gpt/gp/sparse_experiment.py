"""One sparse-predictor run (``model=sr`` or ``model=sgpr``), as ``scripts/train.py`` does it.

data -> paper split -> selection split -> exact model (trained here, or loaded from
``model.exact_checkpoint``) -> inducing points (``model.selection``) -> SR / SGPR ->
BFR on the held-out repetition, timings -> ``metrics.json`` + ``predictor_spec.pt``
(+ ``exact_model.pt`` when the exact model was trained here).

**Selection split.** ``random_best_of`` ranks candidate subsets by their BFR, so it needs
data that is neither the held-out validation repetition (else the reported BFR would have
been selected on) nor the training subset (on which every SR fit looks good). The
training repetitions hold more points than ``data.n_train``; ``model.selection_points`` of
those left over are drawn at random (seed ``data.seed + 1``) as the selection split. The
other methods only report their score on it.

**Models.**

* ``sr``: Subset of Regressors on the selected points, hyperparameters of the exact
  model (``train_hypers: false``, the paper's way) or re-trained on the SR marginal
  likelihood (``train_hypers: true``, ``sr_iter`` Adam steps at ``sr_lr``).
* ``sgpr``: SGPR started from the selected points (``selection: sgpr`` starts from
  ``sgpr_init``) and the exact model's hyperparameters, ``sgpr_iter`` Adam steps at
  ``lr`` on the collapsed bound; exported as the SR mean with the learned points and
  hyperparameters (identical to the SGPR posterior mean).

**Timings.** ``selection_seconds``: choosing the points; ``fit_seconds``: building the
sparse predictor from the exact model (selection + any hyperparameter / SGPR training +
the weight solve); ``exact_fit_seconds``: the exact training (``null`` when loaded).
Latencies are of the frozen eager-torch mean predictor (:class:`SparseMeanPredictor`),
medians over repeated calls, single sample and a 10k batch, with the exact GP's
predictor timed the same way for comparison.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from napas_gpt import __version__
from napas_gpt.data.dataset import GridDataset, Split, paper_split
from napas_gpt.data.source import dataset_from_config
from napas_gpt.data.spatial import estimate_pitch
from napas_gpt.errors import NapasError
from napas_gpt.export.spec import DOMAIN_MARGIN_LENGTHSCALES, save_spec, training_domain
from napas_gpt.gp.experiment import noise_std_from_repetitions, train_config
from napas_gpt.gp.kernels import count_hyperparameters
from napas_gpt.gp.metrics import best_fit_ratio, bfr_ceiling
from napas_gpt.gp.models import DTYPE, DisturbanceGP
from napas_gpt.gp.selection import SELECTION_METHODS, select_inducing
from napas_gpt.gp.sparse import (
    SparseGPR,
    SparseMeanPredictor,
    SubsetOfRegressors,
    fit_sgpr,
    fit_sr_hyperparameters,
)
from napas_gpt.gp.train import load_checkpoint, train_exact
from napas_gpt.io import atomic_write_json

__all__ = ["MODEL_DEFAULTS", "measure_latency", "run_sparse", "selection_split"]

SPARSE_MODELS: tuple[str, ...] = ("sr", "sgpr")

#: Keys of ``cfg.model`` for the sparse models and their defaults.
MODEL_DEFAULTS: dict[str, Any] = {
    "name": "sr",
    "num_inducing": 200,
    "selection": "greedy",
    "n_candidates": 1000,
    "top_k": 5,
    "train_hypers": False,
    "sr_iter": 100,
    "sr_lr": 0.01,
    "sgpr_iter": 300,
    "lr": 0.01,
    "sgpr_init": "kmeans",
    "exact_checkpoint": None,
    "selection_points": 1000,
    "seed": None,
    "clamp_factor": 5.0,
    "domain_margin": DOMAIN_MARGIN_LENGTHSCALES,
}


def _model_config(cfg: DictConfig) -> dict[str, Any]:
    raw = OmegaConf.to_container(cfg.model, resolve=True)
    assert isinstance(raw, dict)
    unknown = set(raw) - set(MODEL_DEFAULTS)
    if unknown:
        raise NapasError(f"model: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
    mc = {**MODEL_DEFAULTS, **raw}
    if mc["name"] not in SPARSE_MODELS:
        raise NapasError(f"model.name={mc['name']!r}: sparse models are {', '.join(SPARSE_MODELS)}")
    if mc["selection"] not in SELECTION_METHODS:
        raise NapasError(
            f"model.selection={mc['selection']!r}; valid: {', '.join(SELECTION_METHODS)}"
        )
    if mc["num_inducing"] is None:
        raise NapasError(f"model.num_inducing must be set for model {mc['name']}")
    if mc["seed"] is None:
        mc["seed"] = int(cfg.data.seed)
    return mc


def selection_split(ds: GridDataset, split: Split, n_points: int, *, seed: int) -> np.ndarray:
    """Indices of up to ``n_points`` training-repetition points outside ``split.train``
    (never the validation repetition), drawn at random with ``seed``; sorted."""
    pool = np.nonzero(np.isin(ds.experiment, split.train_experiments))[0]
    pool = np.setdiff1d(pool, split.train)
    if n_points <= 0 or len(pool) == 0:
        return np.empty(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(pool, size=min(int(n_points), len(pool)), replace=False))


def _exact_model(
    cfg: DictConfig, ds: GridDataset, split: Split, checkpoint: str | None, out_dir: Path
) -> tuple[DisturbanceGP, float | None, float | None, str]:
    """Trained exact model: (model, fit seconds or None, nll or None, where it came from)."""
    kernel = str(cfg.kernel.name)
    train_w, train_y = ds.w[split.train], ds.y[split.train]
    if checkpoint:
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
        return model, None, None, str(checkpoint)
    train_ds = ds.subset(np.isin(ds.experiment, split.train_experiments))
    model = DisturbanceGP(train_w, train_y, kernel)
    model.initialize_from_physics(pitch=estimate_pitch(train_ds))
    extra = {"config": OmegaConf.to_container(cfg, resolve=True), "dataset_sha256": ds.sha256()}
    path = out_dir / "exact_model.pt"
    result = train_exact(model, train_config(cfg), checkpoint_path=path, extra=extra)
    model.cpu()
    return model, result.fit_seconds, result.nll, str(path)


def measure_latency(
    predictor: torch.nn.Module,
    w: np.ndarray,
    *,
    single_repeats: int = 200,
    batch: int = 10_000,
    batch_repeats: int = 5,
) -> tuple[float, float]:
    """Median latency of ``predictor`` (eager torch, no grad): one sample (us) and a
    ``batch``-row call (ms). Rows of ``w`` are tiled up to ``batch``."""
    wt = torch.as_tensor(w, dtype=DTYPE)
    one = wt[:1].clone()
    big = wt[torch.arange(batch) % wt.shape[0]].clone()
    with torch.no_grad():
        for _ in range(10):
            predictor(one)
        t_one = []
        for _ in range(single_repeats):
            t0 = time.perf_counter()
            predictor(one)
            t_one.append(time.perf_counter() - t0)
        predictor(big)
        t_big = []
        for _ in range(batch_repeats):
            t0 = time.perf_counter()
            predictor(big)
            t_big.append(time.perf_counter() - t0)
    return float(np.median(t_one) * 1e6), float(np.median(t_big) * 1e3)


def run_sparse(cfg: DictConfig, out_dir: str | Path) -> dict[str, Any]:
    """Build one sparse predictor as configured; write metrics.json and predictor_spec.pt.

    Returns the metrics dict (also written to ``out_dir/metrics.json``).
    """
    out_dir = Path(out_dir)
    mc = _model_config(cfg)
    ds = dataset_from_config(cfg)
    split = paper_split(
        ds,
        n_train=int(cfg.data.n_train),
        val_experiment=cfg.data.val_experiment,
        seed=int(cfg.data.seed),
    )
    sel_idx = selection_split(ds, split, int(mc["selection_points"]), seed=int(cfg.data.seed) + 1)
    if mc["selection"] == "random_best_of" and len(sel_idx) < 2:
        raise NapasError(
            "model.selection=random_best_of needs a selection split, but the training "
            f"repetitions have no points left beyond data.n_train={cfg.data.n_train}; "
            "lower data.n_train or use another selection"
        )
    sel_w = ds.w[sel_idx] if len(sel_idx) >= 2 else None
    sel_y = ds.y[sel_idx] if len(sel_idx) >= 2 else None

    exact, exact_fit_s, exact_nll, exact_source = _exact_model(
        cfg, ds, split, mc["exact_checkpoint"], out_dir
    )
    exact.eval()
    if exact_nll is None:
        with torch.no_grad():
            exact_nll = float(-exact.marginal_log_likelihood())
    progress = bool(cfg.train.get("progress", True))
    M, method = int(mc["num_inducing"]), str(mc["selection"])

    t_fit = time.perf_counter()
    sel = select_inducing(
        method,
        exact,
        M,
        seed=int(mc["seed"]),
        selection_w=sel_w,
        selection_y=sel_y,
        n_candidates=int(mc["n_candidates"]),
        progress=progress,
        top_k=int(mc["top_k"]),
        sgpr_iter=int(mc["sgpr_iter"]),
        sgpr_lr=float(mc["lr"]),
        sgpr_init=str(mc["sgpr_init"]),
    )
    sgpr: SparseGPR | None = None
    sparse_history: list[float] = []
    if mc["name"] == "sgpr":
        if sel.sgpr is not None:
            sgpr = sel.sgpr
            sparse_history = list(sel.info.get("bound_history", []))
        else:
            sgpr = SparseGPR.from_exact(exact, sel.points)
            torch.manual_seed(int(mc["seed"]))
            sparse_history, _ = fit_sgpr(
                sgpr, int(mc["sgpr_iter"]), float(mc["lr"]), progress=progress
            )
        sr = sgpr.to_subset_of_regressors()
        with torch.no_grad():
            nll = float(-sgpr.collapsed_bound())
        sgpr.eval()
    else:
        sr = SubsetOfRegressors.from_exact(exact, sel.points)
        if mc["train_hypers"]:
            sparse_history = fit_sr_hyperparameters(
                sr, int(mc["sr_iter"]), float(mc["sr_lr"]), progress=progress
            )
        with torch.no_grad():
            nll = float(-sr.marginal_log_likelihood())
    predictor = sr.mean_predictor()
    fit_seconds = time.perf_counter() - t_fit

    w_val, y_val = ds.w[split.val], ds.y[split.val]
    pred = sr.predict(w_val)
    pred_exact = exact.predict_mean(w_val)
    lat_one, lat_batch = measure_latency(predictor, w_val)
    exact_predictor = SparseMeanPredictor(
        exact.covar_module,
        exact.train_z,
        exact.posterior_weights(),
        input_mean=exact.input_mean,
        input_scale=exact.input_scale,
        output_mean=exact.output_mean,
    )
    lat_one_exact, lat_batch_exact = measure_latency(exact_predictor, w_val, batch_repeats=3)
    noise = noise_std_from_repetitions(ds)

    train_w, train_y = ds.w[split.train], ds.y[split.train]
    bfr_sel = None if sel_w is None else best_fit_ratio(sel_y, sr.predict(sel_w))
    hypers = sr.hyperparameters()
    metrics: dict[str, Any] = {
        "kernel": str(cfg.kernel.name),
        "model": mc["name"],
        "n_train": int(len(split.train)),
        "n_val": int(len(split.val)),
        "n_selection_split": int(len(sel_idx)),
        # Kernel + noise hyperparameters (as for the exact model); SGPR also learns the
        # inducing locations, counted separately.
        "n_hyper": count_hyperparameters(sr),
        "n_inducing_parameters": 0 if sgpr is None else int(sgpr.inducing_z.numel()),
        "bfr_val": best_fit_ratio(y_val, pred),
        "bfr_exact": best_fit_ratio(y_val, pred_exact),
        "bfr_selection_split": bfr_sel,
        "bfr_ceiling": bfr_ceiling(y_val, noise),
        "rmse_val": float(np.sqrt(np.mean((y_val - pred) ** 2))),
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
        "train_hypers": bool(mc["train_hypers"]) if mc["name"] == "sr" else True,
        "sparse_loss_history": sparse_history,
        "latency_single_us": lat_one,
        "latency_batch_10k_ms": lat_batch,
        "latency_exact_single_us": lat_one_exact,
        "latency_exact_batch_10k_ms": lat_batch_exact,
        "torch_threads": torch.get_num_threads(),
        "val_experiment": split.val_experiment,
        "dataset": ds.source,
        "dataset_sha256": ds.sha256(),
        "hyperparameters": hypers,
        "hyperparameters_exact": exact.hyperparameters(),
    }
    domain_low, domain_high = training_domain(
        train_w, np.asarray(hypers["rbf_lengthscale_physical"]), float(mc["domain_margin"])
    )
    spec = sr.to_predictor_spec(
        domain_low=domain_low,
        domain_high=domain_high,
        clamp=float(mc["clamp_factor"]) * float(np.abs(train_y).max()),
        metadata={
            "dataset_sha256": ds.sha256(),
            "package_version": __version__,
            "kernel": str(cfg.kernel.name),
            "hyperparameters": hypers,
            "model": mc["name"],
            "selection": method,
            "num_inducing": M,
            "bfr_val": metrics["bfr_val"],
            "bfr_exact": metrics["bfr_exact"],
        },
    )
    save_spec(spec, out_dir / "predictor_spec.pt")
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics
