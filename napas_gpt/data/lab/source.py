"""A lab's file, opened by the reader its content calls for, and the index of the signals
in it that a mapping's ``source`` names.

Readers (named in every error and in the import summary): flat ``.npz``; MATLAB v7 (scipy);
MATLAB v7.3 / HDF5 (h5py, transposition undone); CSV with a header row. Inside a MATLAB file
each variable is recognised by its layout:

* an array (Simulink "Array" save format, or a plain variable): found by its name;
* a Simulink "Structure With Time" (``sig.time``, ``sig.signals.values / dimensions / label``,
  also several signals in one ``signals`` struct array): found by the variable name (one
  signal), ``var.<label>``, the label alone, or the struct path; its ``time`` goes with it;
* a dSPACE ControlDesk recorder struct (``X(i).Data`` time axes, ``Y(k).Name / Data``, linked
  by ``Raster`` or ``XIndex``): found by the signal's name (the model path), any trailing part
  of it (``q_x`` for ``Model Root/Sensors/q_x``), or ``var.Y(k)``; its raster's time goes with it;
* any other struct: each numeric field by its path (``a.b.c``, ``a.s(2).c``).

``re:<pattern>`` matches a signal's full name (``re.search``) and must match one signal.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.data.dataset import read_arrays
from napas_gpt.data.lab.csvfile import read_csv, strip_unit
from napas_gpt.data.lab.matfile import read_mat
from napas_gpt.data.lab.tree import ObjectNode, is_numeric, materialize, shape_of
from napas_gpt.errors import NapasError

__all__ = ["Signal", "SourceFile", "open_source", "SIMULINK", "DSPACE", "ARRAY"]

SIMULINK = "Simulink Structure With Time"
DSPACE = "dSPACE ControlDesk recorder"
ARRAY = "array"
FIELD = "struct field"


@dataclass(eq=False)
class Signal:
    """One signal of a file: ``values`` (as stored), its own ``time`` vector if it has one."""

    name: str
    values: Any
    time: Any = None
    layout: str = ARRAY

    def load(self, where: str) -> tuple[np.ndarray, np.ndarray | None]:
        """``(values (T, k) float64, time (T,) or None)``: rows are samples."""
        raw = materialize(self.values)
        raw = np.asarray(raw)
        if raw.dtype.kind == "c":
            raise NapasError(f"{where}: is complex; a log holds real values")
        if raw.dtype.kind not in "biuf":
            raise NapasError(f"{where}: is not numeric (MATLAB class {raw.dtype})")
        values = raw.astype(np.float64, copy=False)
        time = None
        if self.time is not None:
            t = np.asarray(materialize(self.time), dtype=np.float64).reshape(-1)
            time = t if t.size else None
        n = None if time is None else len(time)
        if values.ndim <= 1:
            values = values.reshape(-1, 1)
        elif values.ndim == 2:
            if n is not None and values.shape[0] != n and values.shape[1] == n:
                values = values.T  # e.g. a dSPACE row vector
            elif n is None and values.shape[0] == 1 and values.shape[1] > 1:
                values = values.T
        elif values.ndim == 3 and (n is None or values.shape[-1] == n):
            # a Simulink matrix signal: dims x dims x T, time last; MATLAB's element order
            values = np.moveaxis(values, -1, 0).reshape(values.shape[-1], -1, order="F")
        else:
            raise NapasError(
                f"{where}: has shape {values.shape}; expected samples x columns"
                + (f" with {n} samples (its time vector)" if n is not None else "")
            )
        if n is not None and values.shape[0] != n:
            raise NapasError(
                f"{where}: has {values.shape[0]} samples but its time vector has {n} "
                f"(wrong dimensions)"
            )
        return values, time


@dataclass
class SourceFile:
    """An opened file: its reader, tree, signal index, texts and undecodable objects."""

    path: Path
    reader: str
    tree: dict[str, Any]
    signals: dict[str, Signal] = field(default_factory=dict)
    aliases: dict[str, list[Signal]] = field(default_factory=dict)
    texts: dict[str, str] = field(default_factory=dict)
    objects: dict[str, str] = field(default_factory=dict)
    handle: Any = None

    def __post_init__(self) -> None:
        for name, node in self.tree.items():
            self._walk(name, node, top=True)

    # ------------------------------------------------------------------- index
    def _add(self, name: str, sig: Signal) -> None:
        self.signals.setdefault(name, sig)

    def _alias(self, name: str, sig: Signal) -> None:
        if name and name not in self.signals:
            group = self.aliases.setdefault(name, [])
            if sig not in group:
                group.append(sig)

    def _walk(self, path: str, node: Any, top: bool = False) -> None:
        if isinstance(node, ObjectNode):
            self.objects[path] = node.classname
        elif isinstance(node, dict):
            if _is_simulink(node):
                self._simulink(path, node)
            elif _is_dspace(node):
                self._dspace(path, node)
            for key, value in node.items():
                self._walk(f"{path}.{key}", value)
        elif isinstance(node, list):
            for i, value in enumerate(node):
                self._walk(f"{path}({i + 1})", value)
        elif isinstance(node, str):
            self.texts[path] = node
        elif is_numeric(node):
            self._add(path, Signal(path, node, None, ARRAY if top else FIELD))

    def _simulink(self, path: str, node: dict[str, Any]) -> None:
        time = node.get("time")
        time = time if is_numeric(time) and int(np.prod(shape_of(time))) > 0 else None
        entries = node["signals"] if isinstance(node["signals"], list) else [node["signals"]]
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict) or not is_numeric(entry.get("values")):
                continue
            sig = Signal(path, entry["values"], time, SIMULINK)
            label = entry.get("label")
            label = label.strip() if isinstance(label, str) else ""
            names = [f"{path}.signals({i + 1})", f"{path}.signals({i + 1}).values"]
            if len(entries) == 1:
                names = [path, f"{path}.signals.values", *names]
            if label:
                names.append(f"{path}.{label}")
            sig.name = names[0] if len(entries) == 1 else (names[-1] if label else names[0])
            for name in names:
                self._add(name, sig)
            self._alias(label, sig)

    def _dspace(self, path: str, node: dict[str, Any]) -> None:
        xs = node["X"] if isinstance(node["X"], list) else [node["X"]]
        ys = node["Y"] if isinstance(node["Y"], list) else [node["Y"]]
        for i, x in enumerate(xs):
            if isinstance(x, dict) and is_numeric(x.get("Data")):
                sig = Signal(f"{path}.X({i + 1})", x["Data"], None, DSPACE)
                self._add(sig.name, sig)
                self._alias(str(x.get("Name") or "").strip(), sig)
        for k, y in enumerate(ys):
            if not isinstance(y, dict) or not is_numeric(y.get("Data")):
                continue
            name = str(y.get("Name") or "").strip()
            sig = Signal(name or f"{path}.Y({k + 1})", y["Data"], _raster(xs, y), DSPACE)
            for full in (f"{path}.Y({k + 1})", f"{path}.Y({k + 1}).Data"):
                self._add(full, sig)
            if name:
                self._add(name, sig)
                parts = [p for p in re.split(r"[/\\]", name.strip('"{}')) if p]
                for j in range(1, len(parts)):
                    self._alias("/".join(parts[j:]), sig)
                inner = re.search(r"\{([^}]*)\}", name)  # ControlDesk's "Group/{label}" names
                if inner:
                    self._alias(inner.group(1).strip(), sig)
            path_field = y.get("Path")
            if isinstance(path_field, str) and path_field.strip() and name:
                self._add(f"{path_field.strip().rstrip('/')}/{name}", sig)

    # ------------------------------------------------------------------- lookup
    def find(self, source: str, where: str) -> Signal | None:
        """The signal ``source`` names; None if nothing does.

        Raises:
            NapasError: an ambiguous name or regular expression, a MATLAB object.
        """
        source = str(source).strip()
        if source.startswith("re:"):
            try:
                pattern = re.compile(source[3:])
            except re.error as err:
                raise NapasError(f"{where}: bad regular expression {source!r} ({err})") from None
            hits = _unique(s for n, s in self.signals.items() if pattern.search(n))
            hits = hits or _unique(
                s for n, group in self.aliases.items() if pattern.search(n) for s in group
            )
            if len(hits) > 1:
                names = ", ".join(repr(s.name) for s in hits[:6])
                raise NapasError(
                    f"{where}: {source!r} matches {len(hits)} signals ({names}"
                    f"{', ...' if len(hits) > 6 else ''}); make it match one"
                )
            return hits[0] if hits else self._object_or_none(source, where)
        if source in self.signals:
            return self.signals[source]
        group = self.aliases.get(source, [])
        if len(group) > 1:
            names = ", ".join(repr(s.name) for s in group[:6])
            raise NapasError(
                f"{where}: {source!r} names {len(group)} signals ({names}); give the full name"
            )
        if group:
            return group[0]
        return self._object_or_none(source, where)

    def _object_or_none(self, source: str, where: str) -> None:
        head = source[3:] if source.startswith("re:") else source
        for name, cls in self.objects.items():
            if head == name or head.startswith((name + ".", name + "(")):
                raise NapasError(object_message(where, name, cls))
        return None

    def unreadable(self, source: str) -> str | None:
        """Why ``source``, which names no signal, is still in the file: what its struct path
        reaches (a cell, text, an empty struct, a missing field); None if it is not there."""
        steps = [s for s in re.split(r"[.(]", str(source).strip()) if s]
        if not steps or steps[0] not in self.tree:
            return None
        node: Any = self.tree[steps[0]]
        here = steps[0]
        for step in steps[1:]:
            key = step.rstrip(")")
            if isinstance(node, dict) and key in node:
                node, here = node[key], f"{here}.{key}"
            elif isinstance(node, list) and key.isdigit() and 1 <= int(key) <= len(node):
                node, here = node[int(key) - 1], f"{here}({key})"
            else:
                fields = ", ".join(list(node)[:8]) if isinstance(node, dict) else ""
                return f"'{here}' is in the file but has no '{key}'" + (
                    f" (its fields: {fields})" if fields else f" (it is {_kind(node)})"
                )
        # A Simulink struct (time, signals) that yields no signal: say what its values are.
        for key in ("signals", "values"):
            if isinstance(node, dict) and key in node:
                node, here = node[key], f"{here}.{key}"
        return f"'{here}' is in the file but is {_kind(node)}, not a numeric signal"

    def available(self, limit: int = 12) -> str:
        names = list(self.signals) + [a for a in self.aliases if a not in self.signals]
        primary = [n for n in names if n in self.signals and "." not in n and "(" not in n]
        shown = (primary or names)[:limit]
        more = len(primary or names) - len(shown)
        parts = [", ".join(shown) + (f", ... ({more} more)" if more > 0 else "")] if shown else []
        if self.objects:
            objs = ", ".join(f"{n} ({c})" for n, c in list(self.objects.items())[:3])
            parts.append(f"MATLAB objects it cannot read: {objs}")
        return "; ".join(parts) or "no numeric variables"

    def layouts(self) -> list[str]:
        return sorted({s.layout for s in self.signals.values()} - {FIELD})

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()
            self.handle = None

    def __enter__(self) -> SourceFile:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _kind(node: Any) -> str:
    """What a tree node is, in MATLAB's words."""
    if isinstance(node, dict):
        return f"a struct with fields {', '.join(list(node)[:8])}" if node else "an empty struct"
    if isinstance(node, list):
        return f"a cell of {len(node)} element(s)"
    if isinstance(node, str):
        return "text (char)"
    if isinstance(node, ObjectNode):
        return f"a MATLAB {node.classname} object"
    shape = "x".join(str(d) for d in shape_of(node)) if hasattr(node, "shape") else "?"
    return f"an empty or non-numeric array ({shape})"


def object_message(where: str, name: str, cls: str) -> str:
    """The one-line error for a MATLAB object: what it is and how to re-export it."""
    if cls == "sparse":
        return f"{where}: variable '{name}' is a sparse matrix; save it as full(...) instead"
    return (
        f"{where}: variable '{name}' is a MATLAB {cls} object, which cannot be read outside "
        f"MATLAB; re-export it as plain arrays: in the To Workspace / logging block set Save "
        f"format to 'Structure With Time' (or 'Array'), or in MATLAB convert it, e.g. "
        f"s.time = ts.Time; s.signals.values = ts.Data; save('file.mat', 's', '-v7')"
    )


def _unique(signals: Iterator[Signal]) -> list[Signal]:
    out: list[Signal] = []
    for s in signals:
        if s not in out:
            out.append(s)
    return out


def _is_simulink(node: dict[str, Any]) -> bool:
    signals = node.get("signals")
    entries = signals if isinstance(signals, list) else [signals]
    return (
        "time" in node
        and signals is not None
        and all(isinstance(e, dict) and "values" in e for e in entries)
    )


def _is_dspace(node: dict[str, Any]) -> bool:
    ys = node.get("Y")
    entries = ys if isinstance(ys, list) else [ys]
    return (
        "X" in node and ys is not None and all(isinstance(e, dict) and "Data" in e for e in entries)
    )


def _raster(xs: list[Any], y: dict[str, Any]) -> Any:
    """The time axis of a dSPACE signal: ``XIndex``, else the X of the same ``Raster``, else
    the only X, else the X as long as the signal."""
    data = [x.get("Data") if isinstance(x, dict) else None for x in xs]
    index = y.get("XIndex")
    if is_numeric(index):
        i = int(np.asarray(materialize(index)).reshape(-1)[0]) - 1
        if 0 <= i < len(xs):
            return data[i]
    raster = y.get("Raster")
    if isinstance(raster, str) and raster.strip():
        for x, d in zip(xs, data):
            if isinstance(x, dict) and str(x.get("Raster") or "").strip() == raster.strip():
                return d
    if len(xs) == 1:
        return data[0]
    length = max(shape_of(y["Data"]), default=0)
    same = [d for d in data if d is not None and max(shape_of(d), default=-1) == length]
    return same[0] if len(same) == 1 else None


def _read_npz(path: Path) -> dict[str, Any]:
    """A flat ``.npz`` (:func:`napas_gpt.data.dataset.read_arrays`, nothing unpickled), its
    0-d string arrays as ``str``."""
    return {
        k: str(v.item()) if v.dtype.kind in "US" and v.ndim == 0 else v
        for k, v in read_arrays(path).items()
    }


def open_source(path: str | Path) -> SourceFile:
    """Open ``path`` with the reader its suffix and header call for."""
    path = Path(path)
    if not path.is_file():
        raise NapasError(f"{path}: file not found")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return SourceFile(path, "flat .npz", _read_npz(path))
    if suffix == ".mat":
        tree, reader, handle = read_mat(path)
        return SourceFile(path, reader, tree, handle=handle)
    if suffix in (".csv", ".tsv", ".txt"):
        tree, reader = read_csv(path)
        src = SourceFile(path, reader, tree)
        for name in list(src.signals):
            src._alias(strip_unit(name), src.signals[name])
        return src
    raise NapasError(
        f"{path}: unsupported file type '{suffix}' (use .mat (v7 or v7.3), .npz or .csv)"
    )
