"""A lab's own data in: Simulink, dSPACE, MATLAB v7.3 and CSV logs through a mapping.

A mapping (``conf/data/log_mapping/<name>.yaml``, ``conf/data/grid_mapping/<name>.yaml``;
schemas in :mod:`napas_gpt.data.lab.mapping`) says where each canonical key is in the lab's
file, in which unit and axis order; the readers (:mod:`napas_gpt.data.lab.source`) find it in
flat ``.npz`` / MATLAB v7 files, Simulink "Structure With Time" and "Array" saves, dSPACE
ControlDesk recorder structs, MATLAB v7.3 (HDF5) files and CSV; :mod:`napas_gpt.data.lab.importer`
puts everything on one time base and returns the validated canonical object::

    from napas_gpt.data.lab import read_log
    log, report = read_log("run42.mat", "mylab")
    print(report.summary(log))

:func:`load_log` / :func:`load_dataset` (``mapping=None``: the canonical file) are what the
tools call, so every one of them reads a lab's file the same way.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from napas_gpt.data import dataset as _dataset
from napas_gpt.data import log as _log
from napas_gpt.data.lab.importer import (
    ImportReport,
    LabDataWarning,
    import_file,
    read_grid,
    read_log,
)
from napas_gpt.data.lab.mapping import (
    GridMappingConfig,
    LogMappingConfig,
    SignalMapping,
    mapping_names,
    register_configs,
    resolve_mapping,
)
from napas_gpt.errors import NapasError

__all__ = [
    "GridMappingConfig",
    "ImportReport",
    "LabDataWarning",
    "LogMappingConfig",
    "SignalMapping",
    "import_file",
    "load_dataset",
    "load_log",
    "mapped_dataset",
    "mapping_names",
    "read_grid",
    "read_log",
    "register_configs",
    "resolve_mapping",
]


def mapped_dataset(data: Mapping[str, Any] | None) -> Any:
    """The grid dataset of a ``data`` config with ``mapping`` set (``data.mapping=mylab
    data.path=grid.mat``); None without a mapping (the caller's usual source)."""
    data = data or {}
    mapping = data.get("mapping")
    if not mapping:
        return None
    path = data.get("path")
    if not path:
        raise NapasError(f"data.mapping={mapping} needs data.path=<the lab's grid file>")
    return read_grid(Path(str(path)).expanduser(), str(mapping))[0]


def load_log(path: str | Path, mapping: Any = None) -> Any:
    """A closed-loop log: canonical (``mapping`` None) or a lab's own file through ``mapping``
    (a ``conf/data/log_mapping`` name, a YAML path or a dict)."""
    if mapping is None:
        return _log.load_log(path)
    return read_log(path, mapping)[0]


def load_dataset(path: str | Path, mapping: Any = None) -> Any:
    """A grid dataset: canonical (``mapping`` None) or a lab's own file through ``mapping``."""
    if mapping is None:
        return _dataset.load_dataset(path)
    return read_grid(path, mapping)[0]
