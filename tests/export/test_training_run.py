"""Tests of napas_gpt.export.training_run: a training run writes its spec, then metrics."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest
from omegaconf import OmegaConf

from napas_gpt.export import load_spec, reference_predict
from napas_gpt.export.pipeline import spec_from_run
from napas_gpt.export.training_run import train_and_export
from napas_gpt.gp.config import ModelConfig
from napas_gpt.gp.metrics import best_fit_ratio
from napas_gpt.gp.train import save_checkpoint
from napas_gpt.testing import quick_exact_model, small_twin_split

N_TRAIN = 200


@pytest.fixture(scope="module")
def data():
    return small_twin_split(n_train=N_TRAIN)


def test_sparse_run_writes_spec_and_metrics(tmp_path, data):
    ds, split = data
    exact = quick_exact_model(ds, split)
    ck = save_checkpoint(exact, tmp_path / "exact.pt")
    model = {
        **asdict(ModelConfig(name="sr")),
        "num_inducing": 30,
        "selection": "kmeans",
        "exact_checkpoint": str(ck),
    }
    cfg = OmegaConf.create(
        {
            "data": {"path": None, "n_train": N_TRAIN, "val_experiment": None, "seed": 0},
            "kernel": {"name": "linear_rbf_periodic"},
            "model": model,
            "train": {"progress": False},
        }
    )
    out = tmp_path / "run"
    metrics = train_and_export(cfg, out, ds)
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(metrics))
    for key in ("latency_single_us", "latency_batch_10k_ms", "latency_exact_single_us"):
        assert on_disk[key] > 0, key
    spec = load_spec(out / "predictor_spec.pt")
    assert spec.metadata["dataset_sha256"] == ds.sha256()
    assert spec.metadata["selection"] == "kmeans" and spec.metadata["num_inducing"] == 30
    w_val, y_val = ds.w[split.val], ds.y[split.val]
    assert best_fit_ratio(y_val, reference_predict(spec, w_val)) == pytest.approx(
        metrics["bfr_val"]
    )
    # box = training min / max widened by domain_margin lengthscales; clamp = 5 max |y|
    lam = spec.rbf_lengthscale * spec.input_scale
    w_tr = ds.w[split.train]
    assert spec.domain_low == pytest.approx(w_tr.min(0) - 0.25 * lam, rel=0, abs=1e-15)
    assert spec.clamp == pytest.approx(5.0 * abs(ds.y[split.train]).max())
    assert spec_from_run(out).n_inducing == 30  # a complete run dir for scripts/export.py
