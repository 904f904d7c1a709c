"""The feedback controller a closed-loop log was made with: the log's ``meta.controller``.

It is part of the log format (:mod:`napas_gpt.data.log`): the simulator writes it from the
controller it ran, and a replay (the gap diagnosis) reads it back to check that it
re-simulates the log with the same controller, or to rebuild that controller. Only the
design settings are stored (the PID + lead + low-pass rules of
:mod:`napas_gpt.sim.control`), not the filter coefficients; this module does not import
the simulator.

A log from another source (a real machine) may carry only some of the settings; a setting
it does not carry is ``None`` here and is not compared.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError

__all__ = ["ControllerMeta"]

_N_AXES = len(AXIS_NAMES)
#: Relative tolerance of :meth:`ControllerMeta.differences` (settings written as JSON text
#: round-trip exactly; this only forgives a re-typed value).
_RTOL = 1e-6
#: Scalar design rules, in the order the log stores them.
_RULES = ("integrator_ratio", "lead_ratio", "lowpass_ratio", "lowpass_damping")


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


@dataclass(frozen=True)
class ControllerMeta:
    """Design settings of a log's six decoupled axis controllers (SI units).

    Attributes:
        bandwidth_hz: target crossover frequency per axis (x, y, z, rx, ry, rz) [Hz].
        fs: controller sample rate [Hz] (the log's rate).
        masses: mass / inertia per axis the gains were designed for [kg, kg m^2], or None.
        integrator_ratio: integrator corner as a fraction of the bandwidth [-], or None.
        lead_ratio: lead zero/pole spread around the bandwidth [-], or None.
        lowpass_ratio: low-pass corner as a multiple of the bandwidth [-], or None.
        lowpass_damping: low-pass damping ratio [-], or None.
        type: free-text description of the controller structure, or None.
    """

    bandwidth_hz: tuple[float, ...]
    fs: float
    masses: tuple[float, ...] | None = None
    integrator_ratio: float | None = None
    lead_ratio: float | None = None
    lowpass_ratio: float | None = None
    lowpass_damping: float | None = None
    type: str | None = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | str, where: str) -> ControllerMeta:
        """Read ``meta.controller`` (a mapping or its JSON text); ``where`` names the log.

        ``bandwidth_hz`` and ``fs`` are required; ``bandwidth_hz`` and ``masses`` may be
        one value for all axes. Unknown keys, missing required ones and bad values are a
        one-line :class:`NapasError`.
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
        missing = [k for k in ("bandwidth_hz", "fs") if data.get(k) is None]
        if missing:
            raise NapasError(f"{where}: meta.controller is missing {missing}")
        masses = data.get("masses")
        rules = {
            k: None if data.get(k) is None else _number(data[k], k, where, positive=True)
            for k in _RULES
        }
        kind = data.get("type")
        return cls(
            bandwidth_hz=_per_axis(data["bandwidth_hz"], "bandwidth_hz", where),
            fs=_number(data["fs"], "fs", where, positive=True),
            masses=None if masses is None else _per_axis(masses, "masses", where),
            type=None if kind is None else str(kind),
            **rules,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able ``meta.controller`` (settings that are None are left out)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @property
    def uniform_bandwidth_hz(self) -> float | None:
        """The bandwidth if all axes share it [Hz], else None."""
        first = self.bandwidth_hz[0]
        same = all(math.isclose(b, first, rel_tol=1e-9) for b in self.bandwidth_hz)
        return first if same else None

    def differences(
        self, other: ControllerMeta, names: Sequence[str] = ("this", "other")
    ) -> list[str]:
        """Settings that differ (relative tolerance 1e-6), as ``key: <a> vs <b>`` lines.

        A setting that either side does not carry (None) is not compared; ``type`` (a
        description) never is. ``names`` label the two sides, e.g. ``("log", "sim")``.
        """
        a_name, b_name = names
        out = []
        for f in fields(self):
            if f.name == "type":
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
