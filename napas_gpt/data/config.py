"""The ``data`` configuration group: which dataset, and the paper's train / validation split.

:class:`DataConfig` is the one source of the defaults; :func:`register_configs` stores it
in Hydra's ConfigStore as ``data/base_data``, which ``conf/data/grid.yaml`` selects, and the
mapping schemas of a lab's files (``data/log_mapping``, ``data/grid_mapping``,
:mod:`napas_gpt.data.lab.mapping`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from napas_gpt.data.dataset import PAPER_TRAINING_POINTS
from napas_gpt.data.lab import mapping as lab_mapping

__all__ = ["DataConfig", "register_configs"]


@dataclass
class DataConfig:
    """``path``: a canonical grid dataset (.npz / .mat); None: generate one on the twin.
    ``n_train``: training points drawn from the non-validation repetitions (the paper:
    five repetitions subsampled to 3600). ``val_experiment``: the held-out repetition
    (None: the last). ``seed``: of the subsampling (:func:`~napas_gpt.data.dataset.paper_split`).
    ``mapping``: how to read a lab's own file at ``path`` (a ``conf/data/grid_mapping/<name>.yaml``
    name or a YAML path; None: a canonical file).
    """

    path: str | None = None
    mapping: str | None = None
    n_train: int = PAPER_TRAINING_POINTS
    val_experiment: int | None = None
    seed: int = 0


def register_configs(cs: Any) -> None:
    """Store the ``data`` group's schema in Hydra's ConfigStore ``cs``."""
    cs.store(group="data", name="base_data", node=DataConfig)
    lab_mapping.register_configs(cs)
