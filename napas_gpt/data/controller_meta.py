r"""The feedback controller a closed-loop log was made with: the log's ``meta.controller``.

It is part of the log format (:mod:`napas_gpt.data.log`): the simulator writes it from the
controller it ran, and a replay (the gap diagnosis) reads it back to re-simulate the log
with the same controller. It holds either or both of

* *design settings*: the PID + lead + low-pass rules of :mod:`napas_gpt.sim.control`
  (``bandwidth_hz``, ``integrator_ratio``, ...), what the simulator writes for its own
  design family; a replay rebuilds that controller from them;
* *coefficients*: any discrete LTI controller per axis, in exactly one of three forms
  (``sos``, ``tf`` or ``ss``), at the rate ``fs``; a replay uses them as given.

A log from another source (a real machine) may carry only some of the settings; a setting
it does not carry is ``None`` here and is not compared. This module does not import the
simulator.

JSON layout (``fs`` is always required; ``bandwidth_hz`` unless coefficients are given)::

    {"fs": 5000.0,
     "bandwidth_hz": 9.5,                  # one value or 6 (x, y, z, rx, ry, rz)
     "masses": [9.4, 9.4, 9.4, 0.07, 0.07, 0.14],   # optional, what it was designed for
     "integrator_ratio": 5.0, "lead_ratio": 3.0,    # optional design rules
     "lowpass_ratio": 8.0, "lowpass_damping": 0.7,
     "type": "free text",                  # optional, never compared

     # and at most one coefficient form, each either ONE entry (used on all six axes)
     # or a list of SIX entries in x, y, z, rx, ry, rz order:
     "sos": [[b0, b1, b2, a0, a1, a2], ...],          # second-order sections (scipy's
                                                     # layout), cascaded: biquads, notches
     "tf":  {"num": [b0, b1, ...], "den": [a0, a1, ...]},   # polynomials in z^-1
     "ss":  {"A": [[...], ...], "B": [[.], ...], "C": [[...]], "D": [[d]]}}

The controller maps the tracking error ``e = ref - q`` [m, rad] to the feedback wrench
``f_fb`` [N, N m]: ``f_fb = C(z) e``, so e.g. ``tf`` is
``C(z) = (b0 + b1 z^-1 + ...) / (a0 + a1 z^-1 + ...)`` and ``ss`` is
``x[k+1] = A x[k] + B e[k]``, ``f_fb[k] = C x[k] + D e[k]`` (``A`` n x n, ``B`` n x 1,
``C`` 1 x n, ``D`` 1 x 1 or a number; ``n = 0``: ``A``, ``B``, ``C`` empty lists). Sections
with ``b2 = a2 = 0`` are first order. Shapes and finiteness are checked here (one-line
:class:`NapasError` naming the key and the axis); stability against the plant is the
replay's check.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError

__all__ = ["COEFFICIENT_FORMS", "ControllerMeta"]

_N_AXES = len(AXIS_NAMES)
#: Relative tolerance of :meth:`ControllerMeta.differences` (settings written as JSON text
#: round-trip exactly; this only forgives a re-typed value).
_RTOL = 1e-6
#: Scalar design rules, in the order the log stores them.
_RULES = ("integrator_ratio", "lead_ratio", "lowpass_ratio", "lowpass_damping")
#: The explicit coefficient forms (at most one per log).
COEFFICIENT_FORMS = ("sos", "tf", "ss")

Vector = tuple[float, ...]
Matrix = tuple[Vector, ...]


def _number(value: Any, key: str, where: str, *, positive: bool) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise NapasError(
            f"{where}: meta.controller.{key} must be a number, got {value!r}"
        ) from None
    if not math.isfinite(number) or (positive and number <= 0.0):
        kind = "a positive number" if positive else "finite"
        raise NapasError(f"{where}: meta.controller.{key} must be {kind}, got {value!r}")
    return number


def _per_axis(value: Any, key: str, where: str) -> tuple[float, ...]:
    """Six positive values from a per-axis list or one scalar (the same on every axis)."""
    items = list(value) if isinstance(value, (list, tuple)) else [value]
    if len(items) not in (1, _N_AXES):
        raise NapasError(
            f"{where}: meta.controller.{key} must be one value or {_N_AXES} "
            f"({', '.join(AXIS_NAMES)}), got {len(items)}"
        )
    numbers = tuple(_number(v, key, where, positive=True) for v in items)
    return numbers * _N_AXES if len(numbers) == 1 else numbers


def _is_list(value: Any) -> bool:
    return isinstance(value, (list, tuple))


def _vector(value: Any, key: str, where: str, *, size: int | None = None) -> Vector:
    """Finite numbers of a coefficient vector (``key`` names it and its axis)."""
    if not _is_list(value):
        raise NapasError(f"{where}: meta.controller.{key} must be a list of numbers, got {value!r}")
    out = []
    for v in value:
        try:
            number = float(v)
        except (TypeError, ValueError):
            raise NapasError(
                f"{where}: meta.controller.{key} must hold numbers, got {v!r}"
            ) from None
        if not math.isfinite(number):
            raise NapasError(f"{where}: meta.controller.{key} must be finite, got {v!r}")
        out.append(number)
    if size is not None and len(out) != size:
        raise NapasError(f"{where}: meta.controller.{key} must have {size} values, got {len(out)}")
    return tuple(out)


def _matrix(value: Any, key: str, where: str, rows: int | None, cols: int | None) -> Matrix:
    """A ``rows x cols`` matrix (None: any) as a tuple of rows."""
    if not _is_list(value):
        raise NapasError(f"{where}: meta.controller.{key} must be a list of rows, got {value!r}")
    if rows is not None and len(value) != rows:
        raise NapasError(
            f"{where}: meta.controller.{key} must have {rows} row(s), got {len(value)}"
        )
    out = tuple(_vector(row, f"{key} row {i}", where, size=cols) for i, row in enumerate(value))
    widths = {len(row) for row in out}
    if len(widths) > 1:
        raise NapasError(f"{where}: meta.controller.{key} rows differ in length {sorted(widths)}")
    return out


def _axes(value: Any, key: str, where: str, single: bool) -> list[tuple[str, Any]]:
    """``(axis label, entry)`` per axis: one entry for all (``single``) or six."""
    if single:
        return [(name, value) for name in AXIS_NAMES]
    if len(value) != _N_AXES:
        raise NapasError(
            f"{where}: meta.controller.{key} must be one entry or {_N_AXES} "
            f"({', '.join(AXIS_NAMES)}), got {len(value)}"
        )
    return list(zip(AXIS_NAMES, value))


def _read_sos(value: Any, where: str) -> tuple[Matrix, ...]:
    if not _is_list(value) or not value:
        raise NapasError(f"{where}: meta.controller.sos must be a non-empty list of sections")
    single = not (_is_list(value[0]) and value[0] and _is_list(value[0][0]))
    out = []
    for axis, entry in _axes(value, "sos", where, single):
        key = f"sos (axis {axis})"
        if not _is_list(entry) or not entry:
            raise NapasError(f"{where}: meta.controller.{key} must be a non-empty list of sections")
        sections = _matrix(entry, key, where, None, 6)
        for i, row in enumerate(sections):
            if row[3] == 0.0:
                raise NapasError(
                    f"{where}: meta.controller.{key} section {i}: a0 must be nonzero "
                    "(rows are [b0 b1 b2 a0 a1 a2])"
                )
        out.append(sections)
    return tuple(out)


def _keyed_axes(
    value: Any, field: str, keys: set[str], form: str, entry_rule: str, where: str
) -> Iterator[tuple[str, Mapping[str, Any]]]:
    """``(key, entry)`` per axis of a ``tf`` / ``ss`` field: one mapping with exactly
    ``keys`` for all axes, or a list of six (``form`` and ``entry_rule`` word the errors).
    A generator, so each axis is checked just before the caller reads it."""
    single = isinstance(value, Mapping)
    if not single and not (_is_list(value) and value):
        raise NapasError(
            f"{where}: meta.controller.{field} must be {form} or a list of {_N_AXES} of them"
        )
    for axis, entry in _axes(value, field, where, single):
        key = f"{field} (axis {axis})"
        if not isinstance(entry, Mapping) or set(map(str, entry)) != keys:
            raise NapasError(f"{where}: meta.controller.{key} {entry_rule}")
        yield key, entry


def _read_tf(value: Any, where: str) -> tuple[tuple[Vector, Vector], ...]:
    form = "{'num': [...], 'den': [...]}"
    out = []
    for key, entry in _keyed_axes(value, "tf", {"num", "den"}, form, f"must be {form}", where):
        num = _vector(entry["num"], f"{key} num", where)
        den = _vector(entry["den"], f"{key} den", where)
        if not num or not den:
            raise NapasError(f"{where}: meta.controller.{key}: num and den must be non-empty")
        if den[0] == 0.0:
            raise NapasError(f"{where}: meta.controller.{key}: den[0] must be nonzero")
        out.append((num, den))
    return tuple(out)


def _read_ss(value: Any, where: str) -> tuple[tuple[Matrix, Matrix, Matrix, Matrix], ...]:
    keys, rule = {"A", "B", "C", "D"}, "must have exactly the keys A, B, C, D"
    out = []
    for key, entry in _keyed_axes(value, "ss", keys, "{'A', 'B', 'C', 'D'}", rule, where):
        a_raw = entry["A"]
        n = len(a_raw) if _is_list(a_raw) else -1
        if n < 0:
            raise NapasError(f"{where}: meta.controller.{key} A must be a list of rows")
        a = _matrix(a_raw, f"{key} A", where, n, n)
        b = _matrix(entry["B"], f"{key} B", where, n, 1) if n else ()
        c = _matrix(entry["C"], f"{key} C", where, 1, n) if n else ((),)
        if n == 0 and (entry["B"] or (entry["C"] and entry["C"] != [[]])):
            raise NapasError(f"{where}: meta.controller.{key}: A is empty, so B and C must be too")
        d_raw = entry["D"]
        d = (
            _matrix(d_raw, f"{key} D", where, 1, 1)
            if _is_list(d_raw)
            else ((_number(d_raw, f"{key} D", where, positive=False),),)
        )
        out.append((a, b, c, d))
    return tuple(out)


def _listed(value: Any) -> Any:
    """Nested tuples as nested lists (JSON-able, and equal after a JSON round trip)."""
    if isinstance(value, tuple):
        return [_listed(v) for v in value]
    return value


@dataclass(frozen=True)
class ControllerMeta:
    """A log's six decoupled axis controllers: design settings and/or coefficients (SI units).

    Attributes:
        bandwidth_hz: target crossover frequency per axis (x, y, z, rx, ry, rz) [Hz], or
            None (only with coefficients).
        fs: controller sample rate [Hz] (the log's rate).
        masses: mass / inertia per axis the gains were designed for [kg, kg m^2], or None.
        integrator_ratio: integrator corner as a fraction of the bandwidth [-], or None.
        lead_ratio: lead zero/pole spread around the bandwidth [-], or None.
        lowpass_ratio: low-pass corner as a multiple of the bandwidth [-], or None.
        lowpass_damping: low-pass damping ratio [-], or None.
        type: free-text description of the controller structure, or None.
        sos: per axis, second-order sections ``(b0, b1, b2, a0, a1, a2)``, or None.
        tf: per axis, ``(num, den)`` in ``z^-1``, or None.
        ss: per axis, ``(A, B, C, D)`` as tuples of rows, or None.
    """

    bandwidth_hz: tuple[float, ...] | None
    fs: float
    masses: tuple[float, ...] | None = None
    integrator_ratio: float | None = None
    lead_ratio: float | None = None
    lowpass_ratio: float | None = None
    lowpass_damping: float | None = None
    type: str | None = None
    sos: tuple[Matrix, ...] | None = None
    tf: tuple[tuple[Vector, Vector], ...] | None = None
    ss: tuple[tuple[Matrix, Matrix, Matrix, Matrix], ...] | None = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | str, where: str) -> ControllerMeta:
        """Read ``meta.controller`` (a mapping or its JSON text); ``where`` names the log.

        ``fs`` is required, and ``bandwidth_hz`` unless coefficients (``sos``, ``tf`` or
        ``ss``, at most one) are given; ``bandwidth_hz`` and ``masses`` may be one value
        for all axes, a coefficient form one entry for all axes (module docstring).
        Unknown keys, missing required ones and bad values or shapes are a one-line
        :class:`NapasError`.
        """
        if isinstance(data, str):
            try:
                data = json.loads(data)
            except json.JSONDecodeError as err:
                raise NapasError(
                    f"{where}: meta.controller is not valid JSON ({err.msg})"
                ) from None
        if not isinstance(data, Mapping):
            raise NapasError(
                f"{where}: meta.controller must be a mapping, got {type(data).__name__}"
            )
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(map(str, data)) - known)
        if unknown:
            raise NapasError(
                f"{where}: meta.controller has unknown key(s) {unknown}, expected {sorted(known)}"
            )
        forms = [k for k in COEFFICIENT_FORMS if data.get(k) is not None]
        if len(forms) > 1:
            raise NapasError(
                f"{where}: meta.controller has coefficients in {len(forms)} forms {forms}; "
                "give one of sos, tf or ss"
            )
        required = ("fs",) if forms else ("bandwidth_hz", "fs")
        missing = [k for k in required if data.get(k) is None]
        if missing:
            extra = " (or the coefficients: sos, tf or ss)" if "bandwidth_hz" in missing else ""
            raise NapasError(f"{where}: meta.controller is missing {missing}{extra}")
        masses = data.get("masses")
        bandwidth = data.get("bandwidth_hz")
        rules = {
            k: None if data.get(k) is None else _number(data[k], k, where, positive=True)
            for k in _RULES
        }
        kind = data.get("type")
        readers = {"sos": _read_sos, "tf": _read_tf, "ss": _read_ss}
        coefficients = {k: readers[k](data[k], where) for k in forms}
        return cls(
            bandwidth_hz=None if bandwidth is None else _per_axis(bandwidth, "bandwidth_hz", where),
            fs=_number(data["fs"], "fs", where, positive=True),
            masses=None if masses is None else _per_axis(masses, "masses", where),
            type=None if kind is None else str(kind),
            **rules,
            **coefficients,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able ``meta.controller`` (settings that are None are left out)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if f.name == "tf":
                value = [{"num": list(num), "den": list(den)} for num, den in value]
            elif f.name == "ss":
                value = [dict(zip("ABCD", _listed(axis))) for axis in value]
            out[f.name] = _listed(value)
        return out

    @property
    def coefficient_form(self) -> str | None:
        """``'sos'``, ``'tf'`` or ``'ss'`` if the meta carries coefficients, else None."""
        return next((k for k in COEFFICIENT_FORMS if getattr(self, k) is not None), None)

    @property
    def uniform_bandwidth_hz(self) -> float | None:
        """The bandwidth if all axes share it [Hz], else None (also without bandwidths)."""
        if self.bandwidth_hz is None:
            return None
        first = self.bandwidth_hz[0]
        same = all(math.isclose(b, first, rel_tol=1e-9) for b in self.bandwidth_hz)
        return first if same else None

    def differences(
        self, other: ControllerMeta, names: Sequence[str] = ("this", "other")
    ) -> list[str]:
        """Settings that differ (relative tolerance 1e-6), as ``key: <a> vs <b>`` lines.

        A setting that either side does not carry (None) is not compared; ``type`` (a
        description) and the coefficients (used as given, never compared) never are.
        ``names`` label the two sides, e.g. ``("log", "sim")``.
        """
        a_name, b_name = names
        out = []
        for f in fields(self):
            if f.name == "type" or f.name in COEFFICIENT_FORMS:
                continue
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a is None or b is None:
                continue
            va = a if isinstance(a, tuple) else (a,)
            vb = b if isinstance(b, tuple) else (b,)
            same = len(va) == len(vb) and all(
                math.isclose(x, y, rel_tol=_RTOL, abs_tol=0.0) for x, y in zip(va, vb)
            )
            if not same:
                show_a = list(a) if isinstance(a, tuple) else a
                show_b = list(b) if isinstance(b, tuple) else b
                out.append(f"{f.name}: {a_name} {show_a} vs {b_name} {show_b}")
        return out
