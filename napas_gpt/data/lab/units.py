"""Units of a lab's signals, converted to SI: one factor per column.

A unit is a string (``mm``, ``um``, ``mrad``, ``urad``, ``deg``, ``N``, ``mN``, ``N*m``,
``ms``, ...; ``SI`` or null: already SI). A mapping gives either

* one unit for all the columns of a key (the key must then have one dimension, e.g. ``t``,
  ``fz``; or every column of a pose must be of that unit's dimension), or
* one unit per column (a list as long as the selected columns, in the source's order), or
* one unit per *dimension* (a shorter list, e.g. ``[mm, mrad]`` for a pose: lengths in mm,
  angles in mrad; ``[N, N*m]`` for a wrench).

Every dimension present in the key's columns must be covered, so ``unit: mm`` on a 6-DOF pose
is refused instead of silently leaving the angles in whatever they were.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from napas_gpt.errors import NapasError

__all__ = ["UNITS", "column_factors", "parse_unit", "to_si", "unit_label"]

LENGTH, ANGLE, FORCE, TORQUE, TIME, NONE = "length", "angle", "force", "torque", "time", "none"
SI_NAMES = {LENGTH: "m", ANGLE: "rad", FORCE: "N", TORQUE: "N*m", TIME: "s", NONE: "1"}

_PREFIX = {"n": 1e-9, "u": 1e-6, "m": 1e-3, "c": 1e-2, "": 1.0, "k": 1e3}


def _table() -> dict[str, tuple[str, float]]:
    units: dict[str, tuple[str, float]] = {}
    for p in ("n", "u", "m", "c", ""):
        units[f"{p}m"] = (LENGTH, _PREFIX[p])
    for p in ("u", "m", ""):
        units[f"{p}rad"] = (ANGLE, _PREFIX[p])
        units[f"{p}s"] = (TIME, _PREFIX[p])
    for p in ("u", "m", "", "k"):
        units[f"{p}N"] = (FORCE, _PREFIX[p])
        for sep in ("*", ".", ""):
            units[f"{p}N{sep}m"] = (TORQUE, _PREFIX[p])
    for sep in ("*", ".", ""):
        units[f"N{sep}mm"] = (TORQUE, 1e-3)
    units["deg"] = (ANGLE, math.pi / 180.0)
    units["mdeg"] = (ANGLE, math.pi / 180.0e3)
    units["arcsec"] = (ANGLE, math.pi / 180.0 / 3600.0)
    units["micron"] = (LENGTH, 1e-6)
    for name in ("1", "-", "count", "index"):
        units[name] = (NONE, 1.0)
    return units


#: Every unit a mapping may name: ``name -> (dimension, factor to SI)``. Case matters
#: (``mN`` is a milli-newton, ``nm`` a nanometre, ``Nm`` a newton metre).
UNITS: dict[str, tuple[str, float]] = _table()


def _normalise(text: str) -> str:
    s = text.strip().replace("µ", "u").replace("μ", "u").replace("·", "*").replace(" ", "")
    return s[1:-1] if len(s) > 2 and s[0] in "[(" and s[-1] in "])" else s


def parse_unit(text: Any, where: str) -> tuple[str | None, float]:
    """``(dimension, factor)`` of one unit string; ``(None, 1.0)`` for ``SI``.

    Raises:
        NapasError: ``"<where>: unit 'furlong' cannot be parsed (known: ...)"``.
    """
    if text is None:
        return None, 1.0
    if not isinstance(text, str):
        raise NapasError(f"{where}: unit must be a string such as 'mm', got {text!r}")
    s = _normalise(text)
    if s.upper() == "SI":
        return None, 1.0
    if s in UNITS:
        return UNITS[s]
    known = ", ".join(sorted(UNITS, key=lambda k: (UNITS[k][0], UNITS[k][1], k)))
    raise NapasError(f"{where}: unit {text!r} cannot be parsed (known: SI, {known})")


def unit_label(dimension: str) -> str:
    """The SI unit of a dimension, as printed in summaries."""
    return SI_NAMES[dimension]


def column_factors(spec: Any, dims: Sequence[str], where: str) -> list[float]:
    """The SI factor of each column, whose dimensions are ``dims`` (see the module doc).

    Raises:
        NapasError: a unit that cannot be parsed, of the wrong dimension, a dimension left
        uncovered, or two units for one dimension.
    """
    dims = list(dims)
    if spec is None or (isinstance(spec, str) and _normalise(spec).upper() == "SI"):
        return [1.0] * len(dims)
    units = [spec] if isinstance(spec, str) else list(spec)
    parsed = [parse_unit(u, where) for u in units]
    if len(units) == len(dims) and len(dims) > 1:  # one per column
        factors = []
        for i, ((dim, factor), name, want) in enumerate(zip(parsed, units, dims)):
            if dim is not None and dim != want:
                raise NapasError(
                    f"{where}: unit {name!r} of column {i + 1} is {_a(dim)}, but that column is {_a(want)}"
                )
            factors.append(factor)
        return factors
    by_dim: dict[str, float] = {}
    for (dim, factor), name in zip(parsed, units):
        if dim is None:
            raise NapasError(
                f"{where}: 'SI' cannot be mixed with other units in a per-dimension list {units}"
            )
        if dim in by_dim:
            raise NapasError(f"{where}: two units for the {dim} columns in {units}")
        if dim not in dims:
            raise NapasError(
                f"{where}: unit {name!r} is {_a(dim)}, but the columns are {_dims_text(dims)}"
            )
        by_dim[dim] = factor
    missing = [d for d in dict.fromkeys(dims) if d not in by_dim]
    if missing:
        cols = [str(i + 1) for i, d in enumerate(dims) if d in missing]
        example = [units[0] if isinstance(units[0], str) else "?"] + [SI_NAMES[d] for d in missing]
        raise NapasError(
            f"{where}: unit {units if len(units) > 1 else units[0]!r} gives no unit for the "
            f"{'/'.join(missing)} column(s) {', '.join(cols)}; name one per dimension, "
            f"e.g. unit: [{', '.join(example)}]"
        )
    return [by_dim[d] for d in dims]


def _a(dim: str) -> str:
    return f"an {dim}" if dim[0] in "aeiou" else f"a {dim}"


def _dims_text(dims: Sequence[str]) -> str:
    return " and ".join(dict.fromkeys(dims)) + " columns"


def to_si(values: np.ndarray, gain: float) -> np.ndarray:
    """``values * gain``; a gain of 1 / integer (mm, um, ms, ...) divides by the integer,
    which is exact whenever the SI value is representable ((x * 1e3) / 1e3 == x far more
    often than (x * 1e3) * 1e-3 == x)."""
    if gain == 1.0:
        return values
    inverse = round(1.0 / gain)
    if inverse != 0 and abs(1.0 / gain - inverse) <= 1e-9 * abs(inverse):
        return values / float(inverse)
    return values * gain
