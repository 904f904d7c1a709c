"""Hydra callback: aggregate a multirun's ``metrics.json`` files when the sweep ends."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from napas_gpt.report.figures import plot_ablation
from napas_gpt.report.tables import collect_metrics, write_tables

SWEEP_COLUMNS = (
    "kernel",
    "model",
    "num_inducing",
    "selection",
    "n_train",
    "n_hyper",
    "bfr_val",
    "bfr_ceiling",
    "nll",
    "fit_seconds",
    "selection_seconds",
    "latency_single_us",
)


def summarize_sweep(sweep_dir: str | Path) -> tuple[Path, Path, Path]:
    """Write ``summary.md``, ``summary.csv`` and ``summary_bfr.png`` into ``sweep_dir``."""
    sweep_dir = Path(sweep_dir)
    rows = collect_metrics(sweep_dir)
    md, cs = write_tables(rows, SWEEP_COLUMNS, sweep_dir / "summary")
    png = plot_ablation(rows, sweep_dir / "summary_bfr.png", ceiling=rows[0].get("bfr_ceiling"))
    return md, cs, png


class SweepSummary(Callback):
    """Registered in ``conf/train.yaml``; runs after the last job of a ``-m`` sweep."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        md, _, _ = summarize_sweep(config.hydra.sweep.dir)
        print(f"sweep summary: {md}")
