"""Hydra callback: aggregate a multirun's ``metrics.json`` files when the sweep ends."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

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
    return _summarize(Path(sweep_dir))[0]


def _summarize(sweep_dir: Path) -> tuple[tuple[Path, ...], list[dict[str, Any]]]:
    """:func:`summarize_sweep`'s files, and the failed jobs it listed."""
    failures = collect_failures(sweep_dir) if sweep_dir.is_dir() else []
    rows = collect_metrics(
        sweep_dir, allow_empty=bool(failures), required=("kernel", "model", "bfr_val")
    )
    footer = "".join(
        [f"\n{len(failures)} job(s) failed:\n\n"]
        + [
            f"- `{Path(f['run_dir']).name}` ({' '.join(f['overrides']) or 'no overrides'}): "
            f"{f['error']}\n"
            for f in failures
        ]
        if failures
        else []
    )
    md, cs = write_tables(rows, SWEEP_COLUMNS, sweep_dir / "summary", md_footer=footer)
    if not rows:
        return (md, cs), failures
    png = plot_ablation(rows, sweep_dir / "summary_bfr.png", ceiling=rows[0].get("bfr_ceiling"))
    return (md, cs, png), failures


class SweepSummary(Callback):
    """Registered in ``conf/train.yaml``; runs after the last job of a ``-m`` sweep. With a
    failed job it says which, and the sweep exits with code 2."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        paths, failures = _summarize(Path(config.hydra.sweep.dir))
        print(f"sweep summary: {paths[0]}")
        if failures:
            print(
                f"error: {len(failures)} job(s) of the sweep failed (listed in {paths[0]})",
                file=sys.stderr,
            )
            sys.exit(2)
