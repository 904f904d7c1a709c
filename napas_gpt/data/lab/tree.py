"""The file-independent picture of a lab's file that the readers produce and the signal
index (:mod:`napas_gpt.data.lab.source`) walks.

A tree is a ``dict`` of variables. Its nodes are: ``dict`` (a MATLAB struct, fields in order),
``list`` (a struct array or a cell array, in MATLAB's linear order), ``str`` (char),
a numeric ``numpy.ndarray`` in MATLAB's own shape (rows x columns x ...), a :class:`LazyArray`
(the same, read from disk when used: v7.3 files may be larger than memory allows twice), or an
:class:`ObjectNode` (something no reader here can decode: a MATLAB object, a sparse matrix).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["LazyArray", "ObjectNode", "materialize", "shape_of"]


@dataclass
class ObjectNode:
    """A value the readers cannot decode. ``classname``: MATLAB's class (``timeseries``,
    ``Simulink.SimulationData.Dataset``, ``sparse``, ...)."""

    classname: str


@dataclass
class LazyArray:
    """A numeric array read on first use; ``shape`` is MATLAB's (already transposed)."""

    shape: tuple[int, ...]
    loader: Callable[[], np.ndarray]

    def load(self) -> np.ndarray:
        return self.loader()


def materialize(node: Any) -> Any:
    return node.load() if isinstance(node, LazyArray) else node


def shape_of(node: Any) -> tuple[int, ...]:
    return node.shape if isinstance(node, LazyArray) else np.shape(node)


def is_numeric(node: Any) -> bool:
    if isinstance(node, LazyArray):
        return True
    return isinstance(node, np.ndarray) and node.dtype.kind in "biufc" and node.dtype.names is None
