r"""A compensation lookup table: a force on one axis as a bilinear function of two signals.

Some corrections are not monomials of the reference: the learned static map's error along
a path (the GP's residual, at the scale of the magnet pitch) is a function of the stage
position with detail far beyond a polynomial. A :class:`CompensationTable` holds it as node
values on a regular grid over two reference signals ``s1, s2`` (usually ``pos_x, pos_y``):

.. math::
    g_d = \mathrm{clip}\big((s_d - o_d) / h_d,\ 0,\ n_d - 1\big),\quad
    i_d = \min(\lfloor g_d \rfloor, n_d - 2),\quad f_d = g_d - i_d,

    T(s) = (1 - f_1)(1 - f_2) V_{i_1 i_2} + f_1 (1 - f_2) V_{i_1 + 1, i_2}
         + (1 - f_1) f_2 V_{i_1, i_2 + 1} + f_1 f_2 V_{i_1 + 1, i_2 + 1}

with origin ``o`` and step ``h`` in the signals' SI units and ``V`` (n1, n2) in N (or N m).
Outside the grid the edge value holds. ``supported`` (n1, n2) marks the nodes the fit had
data next to: a sample that takes more than :data:`UNSUPPORTED_WEIGHT` of its value from
unsupported nodes (the sum of their bilinear weights) is out of the table's domain (the
compensation's out-of-domain flag), because a table learned along one path says nothing
about the stage elsewhere, whatever value its smooth fill gives there.

The evaluators live with the spec (:mod:`napas_gpt.export.compensation`): the literal
:func:`table_value` here is the parity reference; the fast module and the C source read
the flat arrays of :func:`flat_tables`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError

__all__ = [
    "UNSUPPORTED_WEIGHT",
    "CompensationTable",
    "check_table",
    "flat_tables",
    "spec_entry",
    "table_value",
]

UNSUPPORTED_WEIGHT = 0.01
"""Largest share of a sample's value that may come from nodes without data [-]."""

_FIELDS = {"axis", "signals", "origin", "step", "values", "supported", "effect", "note"}


@dataclass
class CompensationTable:
    """``axis += T(ref[signals[0]], ref[signals[1]])`` (module docstring).

    Attributes:
        axis: target axis name (x, y, z, rx, ry, rz).
        signals: the two reference signal names of the grid's axes, e.g. ``("pos_x", "pos_y")``.
        origin: (2,) the first node's signal values [SI units of the signals].
        step: (2,) node spacing (> 0) [same units].
        values: (n1, n2) node values, n1, n2 >= 2 [N or N m].
        supported: (n1, n2) bool, nodes next to the fitted data (default: all).
        effect: the diagnosed finding the table compensates (provenance).
        note: how the values were made.
    """

    axis: str
    signals: tuple[str, str]
    origin: np.ndarray
    step: np.ndarray
    values: np.ndarray
    supported: np.ndarray | None = None
    effect: str = ""
    note: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        """(n1, n2) nodes."""
        n1, n2 = np.shape(self.values)
        return int(n1), int(n2)

    def label(self) -> str:
        n1, n2 = self.shape
        return (
            f"{self.effect or 'table'}: {self.axis} += table({self.signals[0]}, {self.signals[1]})"
            f" {n1} x {n2} nodes, step {self.step[0]:.3g} x {self.step[1]:.3g},"
            f" |value| <= {float(np.abs(self.values).max()):.3g}"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "axis": self.axis,
            "signals": list(self.signals),
            "origin": [float(v) for v in self.origin],
            "step": [float(v) for v in self.step],
            "values": np.asarray(self.values, np.float64).tolist(),
            "supported": np.asarray(self.supported, bool).tolist(),
            "effect": self.effect,
            "note": self.note,
        }


def _numbers(value: Any, where: str, name: str, ndim: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise NapasError(f"{where}: {name} is not numeric ({err})") from None
    if arr.ndim != ndim:
        raise NapasError(f"{where}: {name} must have {ndim} dimension(s), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise NapasError(f"{where}: {name} has a non-finite value")
    return arr


def spec_entry(entry: Any, cls: type, fields: set[str], where: str) -> tuple[Any, str]:
    """``(entry as a cls, where with its effect)``: a compensation term or table given as
    the dataclass or its dict (unknown keys refused), with a valid ``axis``; a one-line
    NapasError naming ``where`` else."""
    if isinstance(entry, dict):
        unknown = sorted(set(entry) - fields)
        if unknown:
            raise NapasError(f"{where}: unknown fields {unknown}")
        try:
            entry = cls(**entry)
        except TypeError as err:
            raise NapasError(f"{where}: {err}") from None
    if not isinstance(entry, cls):
        raise NapasError(f"{where}: expected a {cls.__name__} or dict, got {type(entry).__name__}")
    where = f"{where} ({entry.effect or 'no effect'})"
    if entry.axis not in AXIS_NAMES:
        raise NapasError(f"{where}: axis {entry.axis!r} is not one of {list(AXIS_NAMES)}")
    return entry, where


def check_table(i: int, table: Any, ref_signals: tuple[str, ...]) -> CompensationTable:
    """A validated copy of table ``i`` (a :class:`CompensationTable` or its dict); a
    one-line NapasError naming the table and the field else."""
    table, where = spec_entry(table, CompensationTable, _FIELDS, f"compensation table {i}")
    signals = tuple(str(s) for s in table.signals)
    if len(signals) != 2 or signals[0] == signals[1]:
        raise NapasError(f"{where}: signals must be two different names, got {table.signals!r}")
    for s in signals:
        if s not in ref_signals:
            raise NapasError(f"{where}: signal {s!r} is not a reference signal")
    origin = _numbers(table.origin, where, "origin", 1)
    step = _numbers(table.step, where, "step", 1)
    values = _numbers(table.values, where, "values", 2)
    if origin.shape != (2,) or step.shape != (2,):
        raise NapasError(f"{where}: origin and step must have 2 entries each")
    if not (step > 0).all():
        raise NapasError(f"{where}: step must be > 0, got {step.tolist()}")
    if min(values.shape) < 2:
        raise NapasError(f"{where}: values need at least 2 x 2 nodes, got {values.shape}")
    supported = np.ones(values.shape, bool) if table.supported is None else table.supported
    supported = np.array(supported)
    if supported.shape != values.shape or supported.dtype.kind not in "bui":
        raise NapasError(f"{where}: supported must be a {values.shape} bool array")
    return CompensationTable(
        table.axis, (signals[0], signals[1]), origin, step, values, supported.astype(bool),
        str(table.effect), str(table.note),
    )  # fmt: skip


def _cell(g: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """``(i, f)``: the cell index and the fraction in it of grid coordinates ``g``."""
    g = torch.clamp(g, 0.0, float(n - 1))
    i = torch.clamp(torch.floor(g), max=float(n - 2))
    return i.long(), g - i


def table_value(table: CompensationTable, s1: Tensor, s2: Tensor) -> tuple[Tensor, Tensor]:
    """Literal ``(T(s) (B,), unsupported (B,))`` of one table (module docstring), float64;
    the parity reference of the fast evaluators. Non-finite inputs give NaN and count as
    unsupported (the caller zeroes such rows); they are set to 0 before the cell lookup,
    since ``floor(NaN)`` has no integer index and an infinite input would clamp to an edge."""
    n1, n2 = table.shape
    finite = torch.isfinite(s1) & torch.isfinite(s2)
    s1 = torch.where(finite, s1, torch.zeros_like(s1))
    s2 = torch.where(finite, s2, torch.zeros_like(s2))
    i1, f1 = _cell((s1 - float(table.origin[0])) / float(table.step[0]), n1)
    i2, f2 = _cell((s2 - float(table.origin[1])) / float(table.step[1]), n2)
    v = torch.as_tensor(table.values, dtype=torch.float64)
    missing = (~torch.as_tensor(table.supported)).double()
    value = torch.zeros_like(s1)
    unsupported = torch.zeros_like(s1)
    for w, j1, j2 in (
        ((1 - f1) * (1 - f2), i1, i2),
        (f1 * (1 - f2), i1 + 1, i2),
        ((1 - f1) * f2, i1, i2 + 1),
        (f1 * f2, i1 + 1, i2 + 1),
    ):
        value = value + w * v[j1, j2]
        unsupported = unsupported + w * missing[j1, j2]
    value = torch.where(finite, value, torch.full_like(value, float("nan")))
    return value, (unsupported > UNSUPPORTED_WEIGHT) | ~finite


def flat_tables(tables: list[CompensationTable], ref_signals: tuple[str, ...]) -> dict[str, Any]:
    """The tables as flat arrays (the fast module's buffers and the C source's constants):
    ``axis (T,)``, ``signal (T, 2)`` indices into the reference, ``origin, step (T, 2)``,
    ``size (T, 2)`` nodes, ``offset (T,)`` into ``values / supported`` (row-major, one
    table after the other; one padding 0 when there is no table, as C has no empty array)."""
    n = len(tables)
    values = [np.asarray(t.values, np.float64).ravel() for t in tables]
    sizes = [v.size for v in values]
    return {
        "axis": np.array([AXIS_NAMES.index(t.axis) for t in tables], np.int64),
        "signal": np.array(
            [[ref_signals.index(s) for s in t.signals] for t in tables], np.int64
        ).reshape(n, 2),
        "origin": np.array([t.origin for t in tables], np.float64).reshape(n, 2),
        "step": np.array([t.step for t in tables], np.float64).reshape(n, 2),
        "size": np.array([t.shape for t in tables], np.int64).reshape(n, 2),
        "offset": np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)[:n],
        "values": np.concatenate(values) if n else np.zeros(1),
        "supported": (
            np.concatenate([np.asarray(t.supported, bool).ravel() for t in tables])
            if n
            else np.zeros(1, bool)
        ),
    }
