"""Hydra callback: aggregate a multirun's ``metrics.json`` files when the sweep ends."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from napas_gpt.io import atomic_write_text
from napas_gpt.report.figures import plot_ablation
from napas_gpt.report.tables import collect_failures, collect_metrics, write_tables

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


def summarize_sweep(sweep_dir: str | Path) -> tuple[Path, ...]:
    """Write ``summary.md``, ``summary.csv`` and ``summary_bfr.png`` into ``sweep_dir``.

    Jobs that failed (an ``error.json`` in their folder, written by ``scripts/train.py`` in a
    sweep) are listed under the table with their overrides and error; with no finished job
    there is no figure.
    """
    sweep_dir = Path(sweep_dir)
    failures = collect_failures(sweep_dir) if sweep_dir.is_dir() else []
    rows = collect_metrics(
        sweep_dir, allow_empty=bool(failures), required=("kernel", "model", "bfr_val")
    )
    md, cs = write_tables(rows, SWEEP_COLUMNS, sweep_dir / "summary")
    if failures:
        lines = [f"\n{len(failures)} job(s) failed:\n"] + [
            f"- `{Path(f['run_dir']).name}` ({' '.join(f['overrides']) or 'no overrides'}): "
            f"{f['error']}"
            for f in failures
        ]
        atomic_write_text(md, md.read_text() + "\n".join(lines) + "\n")
    if not rows:
        return md, cs
    png = plot_ablation(rows, sweep_dir / "summary_bfr.png", ceiling=rows[0].get("bfr_ceiling"))
    return md, cs, png


class SweepSummary(Callback):
    """Registered in ``conf/train.yaml``; runs after the last job of a ``-m`` sweep. With a
    failed job it says which, and the sweep exits with code 2."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        md = summarize_sweep(config.hydra.sweep.dir)[0]
        print(f"sweep summary: {md}")
        failures = collect_failures(config.hydra.sweep.dir)
        if failures:
            print(
                f"error: {len(failures)} job(s) of the sweep failed (listed in {md})",
                file=sys.stderr,
            )
            sys.exit(2)
