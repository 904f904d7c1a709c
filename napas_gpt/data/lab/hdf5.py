"""MATLAB v7.3 files (``save -v7.3``, and every file over 2 GB) through h5py, as a tree.

A v7.3 file is HDF5 behind a 512-byte MATLAB header. Each variable is a dataset stored
column-major, so h5py shows it with its dimensions reversed: every array is transposed back
here (``data.T`` reverses all axes), so a T x 6 MATLAB matrix is T x 6 in the tree, as from a
v7 file. Structs are groups (``MATLAB_class='struct'``); a struct *array* stores each field as
a dataset of object references into ``#refs#``; cell arrays are reference datasets with
``MATLAB_class='cell'``; text is uint16 with ``MATLAB_class='char'``; empty values carry
``MATLAB_empty`` and hold their dimensions. Numeric arrays are read only when used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.data.lab.tree import LazyArray, ObjectNode
from napas_gpt.errors import NapasError

__all__ = ["read_mat73", "NUMERIC_CLASSES"]

NUMERIC_CLASSES = {
    "double",
    "single",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "logical",
}


def _attr(obj: Any, name: str) -> str | None:
    value = obj.attrs.get(name)
    if value is None:
        return None
    if isinstance(value, bytes):
        return value.decode("latin1")
    if isinstance(value, np.ndarray) and value.dtype.kind == "S":
        return b"".join(value.reshape(-1).tolist()).decode("latin1")
    return str(value)


def _is_ref_dataset(ds: Any, h5py: Any) -> bool:
    return h5py.check_dtype(ref=ds.dtype) is not None


def _chars(data: np.ndarray) -> str:
    codes = np.asarray(data).T  # MATLAB rows x columns
    if codes.ndim == 1:
        codes = codes[None, :]
    rows = ["".join(chr(int(c)) for c in row) for row in codes.reshape(codes.shape[0], -1)]
    return "\n".join(rows)


def _empty(cls: str | None, ds: Any) -> Any:
    dims = tuple(int(d) for d in np.asarray(ds[()]).reshape(-1))
    if cls == "char":
        return ""
    if cls in ("cell",):
        return []
    if cls == "struct":
        return {}
    return np.zeros(dims if len(dims) >= 2 else (0, 0))


def _load_numeric(ds: Any) -> np.ndarray:
    data = ds[()]
    if data.dtype.names and {"real", "imag"} <= set(data.dtype.names):
        data = data["real"] + 1j * data["imag"]
    return np.asarray(data).T


def _node(obj: Any, f: Any, h5py: Any) -> Any:
    cls = _attr(obj, "MATLAB_class")
    if isinstance(obj, h5py.Group):
        if obj.attrs.get("MATLAB_sparse") is not None:
            return ObjectNode("sparse")
        if cls not in (None, "struct"):
            return ObjectNode(cls)
        return _struct(obj, f, h5py)
    if obj.attrs.get("MATLAB_empty") is not None and int(np.asarray(obj.attrs["MATLAB_empty"])):
        return _empty(cls, obj)
    if obj.attrs.get("MATLAB_object_decode") is not None:
        return ObjectNode(cls or "object")
    if cls == "char":
        return _chars(obj[()])
    if cls == "cell" or (cls is None and _is_ref_dataset(obj, h5py)):
        refs = np.asarray(obj[()]).reshape(-1)  # reversed dims, C order = MATLAB's linear order
        return [_node(f[r], f, h5py) for r in refs]
    if cls is not None and cls not in NUMERIC_CLASSES:
        return ObjectNode(cls)
    if obj.dtype.kind not in "biuf" and not obj.dtype.names:
        return ObjectNode(cls or str(obj.dtype))
    shape = tuple(reversed(obj.shape))
    return LazyArray(shape, lambda ds=obj: _load_numeric(ds))


def _field_names(group: Any) -> list[str]:
    raw = group.attrs.get("MATLAB_fields")
    names: list[str] = []
    if raw is not None:
        for entry in np.asarray(raw, dtype=object).reshape(-1):
            chars = np.asarray(entry).reshape(-1)
            names.append(b"".join(c if isinstance(c, bytes) else bytes(c) for c in chars).decode())
    known = [n for n in names if n in group]
    return known + [n for n in group if n not in known]


def _struct(group: Any, f: Any, h5py: Any) -> Any:
    fields = _field_names(group)
    array_fields = [
        n
        for n in fields
        if isinstance(group[n], h5py.Dataset)
        and _attr(group[n], "MATLAB_class") is None
        and _is_ref_dataset(group[n], h5py)
    ]
    if fields and len(array_fields) == len(fields):  # a struct array: one reference per element
        refs = {n: np.asarray(group[n][()]).reshape(-1) for n in fields}
        count = len(next(iter(refs.values())))
        return [{n: _node(f[refs[n][i]], f, h5py) for n in fields} for i in range(count)]
    return {n: _node(group[n], f, h5py) for n in fields}


def read_mat73(path: Path) -> tuple[dict[str, Any], Any]:
    """``(tree, open h5py.File)`` of a v7.3 file; numeric arrays are read from the file when
    used, so close it only after that."""
    try:
        import h5py  # optional dependency (the lab extra): only v7.3 files need it
    except ImportError:
        raise NapasError(
            f"{path}: is a MATLAB v7.3 (HDF5) file; reading it needs h5py "
            f"(pip install h5py, or pip install 'napas_gpt[lab]'), or re-save it in MATLAB "
            f"with save(file, ..., '-v7') (below 2 GB)"
        ) from None
    try:
        f = h5py.File(path, "r")
    except Exception as err:
        raise NapasError(f"{path}: cannot open MATLAB v7.3 (HDF5) file ({err})") from None
    tree: dict[str, Any] = {}
    for name in f:
        if name.startswith("#"):  # #refs#, #subsystem#
            continue
        tree[name] = _node(f[name], f, h5py)
    return tree, f
