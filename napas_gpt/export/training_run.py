"""A training run with its deployable spec: what ``scripts/train.py`` and the main job run.

:func:`train_and_export` calls the GP runner (:func:`napas_gpt.gp.runner.run_training`),
and for a sparse model builds its :class:`~napas_gpt.export.spec.PredictorSpec`
(out-of-domain box = training min / max widened by ``model.domain_margin`` RBF
lengthscales, ``|output|`` bound = ``model.clamp_factor * max |y_train|``), writes
``predictor_spec.pt`` and times the eager :class:`~napas_gpt.export.torch_export.GPMeanPredictor`
against the same form on the exact GP's N points (:func:`measure_latency`).
``metrics.json`` is written last: a run dir with it is complete (``spec_from_run`` relies
on that).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig

from napas_gpt import __version__
from napas_gpt.data.dataset import GridDataset
from napas_gpt.data.statistics import output_bound, training_domain
from napas_gpt.export.from_gp import spec_from_posterior
from napas_gpt.export.pipeline import SPEC_NAME
from napas_gpt.export.spec import PredictorSpec, save_spec
from napas_gpt.export.torch_export import GPMeanPredictor
from napas_gpt.gp.runner import TrainingRun, run_training
from napas_gpt.io import atomic_write_json
from napas_gpt.twin.source import dataset_from_config

__all__ = ["measure_latency", "run_spec", "train_and_export"]


def run_spec(run: TrainingRun, dataset_sha256: str) -> PredictorSpec:
    """The predictor spec of a sparse :class:`TrainingRun` (see the module docstring)."""
    if run.posterior is None:
        raise ValueError("run_spec needs a sparse run (model=sr or model=sgpr)")
    m, mc = run.metrics, run.model
    low, high = training_domain(
        run.train_w, run.posterior.rbf_lengthscale_physical, float(mc.domain_margin)
    )
    return spec_from_posterior(
        run.posterior,
        domain_low=low,
        domain_high=high,
        clamp=output_bound(run.train_y, float(mc.clamp_factor)),
        metadata={
            "dataset_sha256": dataset_sha256,
            "package_version": __version__,
            "kernel": m["kernel"],
            "hyperparameters": m["hyperparameters"],
            "model": m["model"],
            "selection": m["selection"],
            "num_inducing": m["num_inducing"],
            "bfr_val": m["bfr_val"],
            "bfr_exact": m["bfr_exact"],
        },
    )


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
    wt = torch.as_tensor(w, dtype=torch.float64)
    one = wt[:1].clone()
    big = wt[torch.arange(batch) % wt.shape[0]].clone()
    with torch.no_grad():
        for _ in range(10):
            predictor(one)
        t_one = _median_seconds(predictor, one, single_repeats)
        predictor(big)
        t_big = _median_seconds(predictor, big, batch_repeats)
    return t_one * 1e6, t_big * 1e3


def _median_seconds(predictor: torch.nn.Module, w: torch.Tensor, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor(w)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _latencies(run: TrainingRun, spec: PredictorSpec) -> dict[str, Any]:
    assert run.exact is not None
    lat_one, lat_batch = measure_latency(GPMeanPredictor(spec).eval(), run.w_val)
    exact_spec = spec_from_posterior(
        run.exact,
        domain_low=spec.domain_low,
        domain_high=spec.domain_high,
        clamp=spec.clamp,
        model="exact",
    )
    lat_one_exact, lat_batch_exact = measure_latency(
        GPMeanPredictor(exact_spec).eval(), run.w_val, batch_repeats=3
    )
    return {
        "latency_single_us": lat_one,
        "latency_batch_10k_ms": lat_batch,
        "latency_exact_single_us": lat_one_exact,
        "latency_exact_batch_10k_ms": lat_batch_exact,
        "torch_threads": torch.get_num_threads(),
    }


def train_and_export(
    cfg: DictConfig, out_dir: str | Path, dataset: GridDataset | None = None
) -> dict[str, Any]:
    """Train as ``cfg`` says on ``dataset`` (default: the one ``cfg`` names,
    :func:`~napas_gpt.twin.source.dataset_from_config`); write ``predictor_spec.pt`` (sparse
    models) and then ``metrics.json`` into ``out_dir``. Returns the metrics."""
    out_dir = Path(out_dir)
    if dataset is None:
        dataset = dataset_from_config(cfg)
    run = run_training(cfg, out_dir, dataset)
    metrics = dict(run.metrics)
    if run.posterior is not None:
        spec = run_spec(run, dataset.sha256())
        metrics.update(_latencies(run, spec))
        save_spec(spec, out_dir / SPEC_NAME)
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics
