"""MATLAB files up to v7 (``save -v7``, Simulink's and ControlDesk's default) through
``scipy.io.loadmat``, as a tree (:mod:`napas_gpt.data.lab.tree`); v7.3 files are detected
from their header and handed to :mod:`napas_gpt.data.lab.hdf5`.

MATLAB objects (``timeseries``, ``Simulink.SimulationData.Dataset``, ``string``, tables)
cannot be decoded outside MATLAB: they become :class:`~napas_gpt.data.lab.tree.ObjectNode`
entries, and using one is a one-line error saying how to re-export it.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io
from scipy.io.matlab import MatlabFunction, MatlabObject, MatlabOpaque

from napas_gpt.data.lab.hdf5 import read_mat73
from napas_gpt.data.lab.tree import ObjectNode
from napas_gpt.errors import NapasError

__all__ = ["V73_HEADER", "is_mat73", "read_mat"]

V73_HEADER = b"MATLAB 7.3 MAT-file"
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def is_mat73(path: Path) -> bool:
    """True for a MATLAB v7.3 file: its text header, or HDF5's signature after the 512-byte
    userblock (or at the start)."""
    with open(path, "rb") as fh:
        head = fh.read(520)
    return (
        head.startswith(V73_HEADER)
        or head[512:520] == _HDF5_SIGNATURE
        or head[:8] == (_HDF5_SIGNATURE)
    )


def _opaque_class(value: Any) -> tuple[str | None, str]:
    """(variable name, class) of a scipy ``MatlabOpaque``.

    scipy < 1.18 names the record's fields ``s0`` (variable name), ``s1`` (type system,
    ``MCOS``) and ``s2`` (class); later releases name them otherwise (``_TypeSystem``,
    ``_Class``, ...), so a field is also found by a name that says what it holds.
    """
    names = [str(n) for n in (getattr(getattr(value, "dtype", None), "names", None) or ())]
    if not names or not getattr(value, "size", 0):
        return None, "object"

    def field(legacy: str, word: str) -> str:
        key = legacy if legacy in names else next((n for n in names if word in n.lower()), None)
        if key is None:
            return ""
        try:
            f = value[0][key]
        except (KeyError, ValueError, IndexError, TypeError):
            return ""
        return f.decode("latin1") if isinstance(f, bytes) else ("" if f is None else str(f))

    var, cls, system = field("s0", "name"), field("s2", "class"), field("s1", "typesystem")
    return (var or None), cls or system or "object"


def _node(value: Any) -> Any:
    if isinstance(value, MatlabOpaque):
        return ObjectNode(_opaque_class(value)[1])
    if isinstance(value, MatlabObject):
        return ObjectNode(str(getattr(value, "classname", "object")))
    if isinstance(value, MatlabFunction):
        return ObjectNode("function_handle")
    if hasattr(value, "tocsc"):  # scipy.sparse
        return ObjectNode("sparse")
    if not isinstance(value, np.ndarray):
        return value
    if value.dtype.names is not None:  # struct (array)
        flat = value.reshape(-1, order="F")
        items = [{name: _node(rec[name]) for name in value.dtype.names} for rec in flat]
        return items[0] if value.size == 1 else items
    if value.dtype.kind == "O":  # cell array
        return [_node(v) for v in value.reshape(-1, order="F")]
    if value.dtype.kind in "US":
        rows = [str(r) for r in value.reshape(-1).tolist()]
        return "\n".join(rows) if rows else ""
    return value


V73_LABEL = "MATLAB v7.3 (HDF5)"


def read_mat(path: Path) -> tuple[dict[str, Any], str, Any]:
    """``(tree, reader label, open file or None)`` of a ``.mat`` file of any version (a v7.3
    file stays open for its lazily read arrays: close it when done)."""
    if is_mat73(path):
        tree, handle = read_mat73(path)
        return tree, V73_LABEL, handle
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy warns on objects it cannot decode
            raw = scipy.io.loadmat(
                str(path), squeeze_me=False, chars_as_strings=True, struct_as_record=True
            )
    except NotImplementedError:  # a v7.3 file the header check missed
        tree, handle = read_mat73(path)
        return tree, V73_LABEL, handle
    except Exception as err:
        raise NapasError(f"{path}: cannot read MATLAB file ({type(err).__name__}: {err})") from None
    tree: dict[str, Any] = {}
    for name, value in raw.items():
        if isinstance(value, MatlabOpaque):
            continue  # every top-level object: below
        if not name.startswith("__"):
            tree[name] = _node(value)
    if any(isinstance(value, MatlabOpaque) for value in raw.values()):
        for value in _top_level_objects(path):
            var, cls = _opaque_class(value)
            tree[var or "None"] = ObjectNode(cls)
    return tree, "MATLAB v7", None


def _top_level_objects(path: Path) -> list[Any]:
    """Every top-level MATLAB object of a v5/v7 file, each read from its own variable.

    scipy's ``loadmat`` files a top-level object under the key ``'None'`` (its name is in
    the object's ``s0``), so of several -- To Workspace blocks saving timeseries -- only
    the last survives; split into one-variable files, each is read on its own.
    """
    with open(path, "rb") as stream, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        objects = []
        for _, part in scipy.io.matlab.varmats_from_mat(stream):
            raw = scipy.io.loadmat(part, squeeze_me=False, struct_as_record=True)
            objects += [v for v in raw.values() if isinstance(v, MatlabOpaque)]
    return objects
