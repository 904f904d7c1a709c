"""Files in a lab's layouts: for the tests, and to try a mapping before the lab's own files
exist. The inverse of the readers: a tree (dicts = structs, lists of dicts = struct arrays,
other lists = cells, str = char, arrays in MATLAB's shape) saved as MATLAB v7 (scipy) or v7.3
(h5py, in MATLAB's own HDF5 layout: the 512-byte header, column-major datasets, ``MATLAB_class``
attributes, struct arrays and cells as references into ``#refs#``), and CSV text.

Layout builders: :func:`simulink_struct` (To Workspace, Structure With Time),
:func:`simulink_struct_array` (several signals sharing one time, as a Scope saves them) and
:func:`dspace_recorder` (ControlDesk: ``X`` time rasters, ``Y`` signals with model-path names).
"""

from __future__ import annotations

import csv
import io
import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

from napas_gpt.data.lab.matfile import V73_HEADER
from napas_gpt.io import atomic_path

__all__ = [
    "dspace_recorder",
    "save_csv",
    "save_mat",
    "simulink_struct",
    "simulink_struct_array",
]


def _column(t: Any) -> np.ndarray:
    return np.asarray(t, dtype=np.float64).reshape(-1, 1)


def _signal_entry(values: Any, label: str) -> dict[str, Any]:
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(-1, 1) if v.ndim == 1 else v
    return {
        "values": v,
        "dimensions": np.array([[float(v.shape[1])]]),
        "label": label,
        "title": "",
        "plotStyle": np.array([[0.0, 0.0]]),
    }


def simulink_struct(time: Any, values: Any, label: str = "", block: str = "") -> dict[str, Any]:
    """A To Workspace block's "Structure With Time": ``time`` T x 1, ``signals.values`` T x k."""
    return {"time": _column(time), "signals": _signal_entry(values, label), "blockName": block}


def simulink_struct_array(
    time: Any, signals: Sequence[tuple[str, Any]], block: str = ""
) -> dict[str, Any]:
    """Several signals on one ``time``: ``signals(k).values / label``, as a Scope saves them."""
    entries = [_signal_entry(values, label) for label, values in signals]
    return {"time": _column(time), "signals": entries, "blockName": block}


def dspace_recorder(
    rasters: Mapping[str, Any],
    signals: Sequence[tuple[str, Any, str] | tuple[str, Any, str, str]],
    description: str = "ControlDesk recording",
) -> dict[str, Any]:
    """A ControlDesk recorder struct: ``X(i)`` per raster (``Name``, ``Data`` 1 x T, ``Raster``),
    ``Y(k)`` per signal ``(name, data, raster[, unit])`` (``Name``, ``Data`` 1 x T, ``Raster``)."""
    xs = [
        {"Name": name, "Type": "", "Data": _column(t).T, "Unit": "s", "Raster": name}
        for name, t in rasters.items()
    ]
    ys = []
    for entry in signals:
        name, data, raster = entry[0], entry[1], entry[2]
        unit = entry[3] if len(entry) > 3 else ""
        ys.append(
            {
                "Name": name,
                "Type": "",
                "Data": _column(data).T,
                "Unit": unit,
                "Raster": raster,
            }
        )
    return {"Description": description, "X": xs, "Y": ys}


def _struct_fields(elements: Sequence[Mapping[str, Any]]) -> list[str]:
    """The field names of a struct array: every element's, in first-seen order (MATLAB
    gives all elements all fields; one an element lacks is ``[]`` there)."""
    return list(dict.fromkeys(k for e in elements for k in e))


#: What a struct array's element holds for a field it lacks: MATLAB's ``[]``.
_EMPTY = np.zeros((0, 0))


# ---------------------------------------------------------------------------- v7 (scipy)
def _to_scipy(node: Any) -> Any:
    if isinstance(node, Mapping):
        return {k: _to_scipy(v) for k, v in node.items()}
    if isinstance(node, list):
        if node and all(isinstance(v, Mapping) for v in node):
            names = _struct_fields(node)
            arr = np.empty((1, len(node)), dtype=[(n, object) for n in names])
            for i, v in enumerate(node):
                for n in names:
                    arr[0, i][n] = _to_scipy(v.get(n, _EMPTY))
            return arr
        cell = np.empty((1, len(node)), dtype=object)
        for i, v in enumerate(node):
            cell[0, i] = _to_scipy(v)
        return cell
    return node


# ---------------------------------------------------------------------------- v7.3 (h5py)
_H5_CLASS = {
    "f8": "double",
    "f4": "single",
    "i1": "int8",
    "u1": "uint8",
    "i2": "int16",
    "u2": "uint16",
    "i4": "int32",
    "u4": "uint32",
    "i8": "int64",
    "u8": "uint64",
}


class _H5Writer:
    def __init__(self, f: Any, h5py: Any) -> None:
        self.f, self.h5py = f, h5py
        self.refs = f.create_group("#refs#")
        self.names = (
            "".join(p)
            for n in itertools.count(1)
            for p in itertools.product("abcdefghij", repeat=n)
        )

    def _ref(self, node: Any) -> Any:
        name = next(self.names)
        return self.write(self.refs, name, node).ref

    def write(self, parent: Any, name: str, node: Any) -> Any:
        h5py = self.h5py
        if isinstance(node, Mapping):
            g = parent.create_group(name)
            g.attrs["MATLAB_class"] = np.bytes_("struct")
            self._fields(g, list(node))
            for k, v in node.items():
                self.write(g, k, v)
            return g
        if isinstance(node, list) and node and all(isinstance(v, Mapping) for v in node):
            g = parent.create_group(name)  # a 1 x k struct array: a reference per element
            g.attrs["MATLAB_class"] = np.bytes_("struct")
            fields = _struct_fields(node)
            self._fields(g, fields)
            for k in fields:
                refs = np.array([self._ref(v.get(k, _EMPTY)) for v in node], dtype=h5py.ref_dtype)
                g.create_dataset(k, data=refs.reshape(len(node), 1))
            return g
        if isinstance(node, list):
            refs = np.array([self._ref(v) for v in node], dtype=h5py.ref_dtype)
            ds = parent.create_dataset(name, data=refs.reshape(len(node), 1))
            ds.attrs["MATLAB_class"] = np.bytes_("cell")
            return ds
        if isinstance(node, str):
            if not node:
                ds = parent.create_dataset(name, data=np.array([0, 0], dtype=np.uint64))
                ds.attrs["MATLAB_empty"] = np.uint8(1)
            else:
                codes = np.array([ord(c) for c in node], dtype=np.uint16).reshape(len(node), 1)
                ds = parent.create_dataset(name, data=codes)
            ds.attrs["MATLAB_class"] = np.bytes_("char")
            ds.attrs["MATLAB_int_decode"] = np.int32(2)
            return ds
        arr = np.asarray(node)
        if arr.ndim < 2:
            arr = arr.reshape(-1, 1) if arr.ndim == 1 else arr.reshape(1, 1)
        cls = "logical" if arr.dtype.kind == "b" else _H5_CLASS.get(arr.dtype.str[1:])
        if cls is None:
            raise ValueError(
                f"{name}: a {arr.dtype} array cannot be written to a v7.3 file here "
                f"(real numbers, integers and logicals only)"
            )
        if arr.size == 0:
            ds = parent.create_dataset(name, data=np.array(arr.shape, dtype=np.uint64))
            ds.attrs["MATLAB_empty"] = np.uint8(1)
        else:
            data = arr.astype(np.uint8) if cls == "logical" else arr
            ds = parent.create_dataset(name, data=np.ascontiguousarray(data.T))  # column-major
        ds.attrs["MATLAB_class"] = np.bytes_(cls)
        if cls == "logical":
            ds.attrs["MATLAB_int_decode"] = np.int32(1)
        return ds

    def _fields(self, g: Any, names: list[str]) -> None:
        vlen = self.h5py.vlen_dtype(np.dtype("S1"))
        value = np.empty(len(names), dtype=object)
        for i, n in enumerate(names):
            value[i] = np.array(list(n.encode()), dtype=np.uint8).view("S1")
        g.attrs.create("MATLAB_fields", value, dtype=vlen)


def _mat73(path: Path, tree: Mapping[str, Any]) -> None:
    import h5py  # optional dependency (the lab extra): only v7.3 files need it

    with h5py.File(path, "w", userblock_size=512) as f:
        writer = _H5Writer(f, h5py)
        for name, node in tree.items():
            writer.write(f, name, node)
    text = V73_HEADER + b", Platform: GLNXA64, Created on: napas_gpt writers HDF5 schema 1.00 ."
    header = text.ljust(116, b" ") + b" " * 8 + b"\x00\x02" + b"IM"
    with open(path, "r+b") as fh:
        fh.write(header.ljust(512, b"\x00"))


def save_mat(path: str | Path, tree: Mapping[str, Any], version: str = "7") -> Path:
    """Save ``tree`` atomically as a MATLAB file, ``version`` ``"7"`` or ``"7.3"``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if version == "7.3":
            _mat73(tmp, tree)
        elif version == "7":
            data = {k: _to_scipy(v) for k, v in tree.items()}
            scipy.io.savemat(str(tmp), data, oned_as="column", long_field_names=True)
        else:
            raise ValueError(f"version must be '7' or '7.3', got {version!r}")
    return path


def save_csv(path: str | Path, columns: Mapping[str, Any], delimiter: str = ",") -> Path:
    """Save named columns (each T values) as CSV with one header row, full precision."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=np.float64).reshape(-1) for n in names])
    header = io.StringIO()  # quoted where a name holds the delimiter or a quote
    csv.writer(header, delimiter=delimiter, lineterminator="").writerow(names)
    lines = [header.getvalue()]
    lines += [delimiter.join(f"{v:.17g}" for v in row) for row in data]
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path
