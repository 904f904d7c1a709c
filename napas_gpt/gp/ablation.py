"""The kernel ablation (paper Table 1) under both initialisations, ``train.init``.

The marginal likelihood of these kernels is multimodal. ``physics`` starts Adam at the
FFT pitch and pitch-scale lengthscales; ``default`` at gpytorch's raw-parameter zeros
(exp(0) = 1 for the log-scale lengthscales, in standard deviations of each input, and the
outputscale; softplus(0) = 0.69 for the rest: a 0.69 m period against a 27 mm pitch). Where the two starts end in different optima the BFR
tells which one the paper's Table 1 resembles. :func:`init_ablation` trains what is missing
(exact models, the run's own split) and :func:`init_ablation_table` lays the rows out beside
the paper, for the main job's report.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from napas_gpt.constants import PAPER_TABLE1_BFR
from napas_gpt.data.dataset import GridDataset
from napas_gpt.errors import NapasError
from napas_gpt.gp.runner import run_training
from napas_gpt.gp.train import INIT_METHODS

__all__ = ["init_ablation", "init_ablation_table"]


def init_ablation(
    cfg: DictConfig,
    dataset: GridDataset,
    out_dir: str | Path,
    kernels: Sequence[str],
    *,
    inits: Sequence[str] = INIT_METHODS,
    existing: Iterable[Mapping[str, Any]] = (),
) -> list[dict[str, Any]]:
    """Exact-model metrics for every ``kernel x init`` on ``dataset`` (``cfg`` as for
    ``scripts/train.py``); rows in ``existing`` (metrics dicts with ``kernel`` and ``init``,
    e.g. the report's own ablation) are reused, not retrained. Checkpoints go to
    ``out_dir/kernel=<k>,init=<i>/``. Returns one metrics dict per pair, in order."""
    for init in inits:
        if init not in INIT_METHODS:
            raise NapasError(f"init_ablation: init {init!r}; valid: {', '.join(INIT_METHODS)}")
    have = {(r["kernel"], r.get("init", "physics")): dict(r) for r in existing}
    rows = []
    for init in inits:
        for kernel in kernels:
            if (kernel, init) not in have:
                run_cfg = OmegaConf.merge(
                    cfg,
                    {
                        "kernel": {"name": kernel},
                        "model": {"name": "exact"},
                        "train": {"init": init},
                    },
                )
                path = Path(out_dir) / f"kernel={kernel},init={init}"
                path.mkdir(parents=True, exist_ok=True)
                have[(kernel, init)] = run_training(run_cfg, path, dataset).metrics
            rows.append({**have[(kernel, init)], "init": init})
    return rows


def init_ablation_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown: one row per kernel, the held-out BFR [%] per init beside paper Table 1."""
    inits = list(dict.fromkeys(r["init"] for r in rows))
    kernels = list(dict.fromkeys(r["kernel"] for r in rows))
    bfr = {(r["kernel"], r["init"]): r["bfr_val"] for r in rows}
    head = "| kernel | " + " | ".join(f"BFR % (init={i})" for i in inits) + " | paper Table 1 |"
    lines = [head, "|---|" + "---:|" * (len(inits) + 1)]
    for kernel in kernels:
        cells = [f"{bfr[(kernel, i)]:.2f}" if (kernel, i) in bfr else "-" for i in inits]
        paper = PAPER_TABLE1_BFR.get(kernel)
        lines.append(
            f"| {kernel} | "
            + " | ".join(cells)
            + f" | {'-' if paper is None else f'{paper:.2f}'} |"
        )
    return "\n".join(lines)
