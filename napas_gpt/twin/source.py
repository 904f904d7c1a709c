"""Where a dataset comes from: a user's file (``data.path``) or a fresh twin experiment.

The choice lives with the twin, which may import :mod:`napas_gpt.data`; the data package
itself never imports the twin.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from napas_gpt.data.dataset import GridDataset, load_dataset
from napas_gpt.data.lab import mapped_dataset
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin


def dataset_from_config(cfg: Mapping[str, Any]) -> GridDataset:
    """``cfg.data.mapping`` set: read a lab's own grid file through that mapping
    (:func:`~napas_gpt.data.lab.mapped_dataset`). ``cfg.data.path`` set: load that file
    (measured or twin-made, same format). Otherwise run the paper's grid experiment on the
    twin described by ``cfg.twin``."""
    data = cfg.get("data") or {}
    mapped = mapped_dataset(data)
    if mapped is not None:
        return mapped
    path = data.get("path")
    if path:
        return load_dataset(Path(str(path)).expanduser())
    twin = build_twin(cfg["twin"])
    grid = GridSpec(**dict(cfg["grid"]))
    return grid_experiment(twin, grid, seed=int(cfg["twin"].get("seed", 0)))
