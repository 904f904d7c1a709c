r"""The effect plug-in interface: what the twin implements, the simulator calls, the gap fits.

An :class:`Effect` is a named physical term with ``enabled`` and ``scale`` (1 = the
documented default magnitude). Three kinds:

* :class:`StaticEffect` (``kind = "static"``): a z force ``F(w)`` [N] of the GP input ``w``
  (..., 8) -- what a settled grid experiment sees;
* :class:`DynamicEffect` (``kind = "dynamic"``): an additive wrench
  ``force(state) -> (B, T, 6)`` [N, N m] from the loop signals of a :class:`LoopState`;
* :class:`SensorEffect` (``kind = "sensor"``): a measurement error
  ``measurement_error(state) -> (B, T, 6)`` [m, rad] added to the true pose.

Loop effects must be *causal*: sample ``k`` of the output may depend on samples ``<= k``
only, and the signal before the first sample is taken as constant (the stage rested
there); ``history_samples`` says how many samples (including the current one) an effect
needs to see. All are torch functions, so their parameters can be fitted by gradient
descent (:meth:`LoopEffect.trainable`).

This module sits below the twin (the implementations, :mod:`napas_gpt.twin.effects` and
:mod:`napas_gpt.twin.loop_effects`), the simulator (:mod:`napas_gpt.sim`) and the gap's
candidate terms, so none of them depends on another to share it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError, finite_number

__all__ = [
    "DTYPE",
    "Check",
    "DynamicEffect",
    "Effect",
    "LoopEffect",
    "LoopState",
    "SensorEffect",
    "StaticEffect",
    "above",
    "axis_mask",
    "flag",
    "named_axes",
    "named_axis",
    "on_axis",
    "parse_axes",
    "parse_axis",
]

DTYPE = torch.float64


#: A parameter check: ``check(value, name, where)`` is the value to store, or it raises a
#: one-line :class:`NapasError` naming ``name`` and ``where``.
Check = Callable[[Any, str, str], Any]


class Effect(nn.Module):
    """A named physical term with parameters, switchable and scalable.

    A subclass lists its own keyword parameters in :attr:`defaults` (name: default, in
    order); ``Effect.__init__`` takes them as keywords and stores each as the attribute of
    that name, passed through its entry in :attr:`checks` (else :meth:`check`). An effect
    that needs more than stored values writes its own ``__init__`` (a keyword-only
    signature, ``**switches`` passed on), as a plug-in may.

    Args:
        enabled: whether the effect acts at all.
        scale: multiplier on the effect's default (realistic) magnitude.
        **values: the parameters of :attr:`defaults`.
    """

    name: str = "effect"
    #: ``static`` (force from w), ``dynamic`` (force from motion) or ``sensor``.
    kind: str = "static"
    defaults: ClassVar[dict[str, Any]] = {}
    checks: ClassVar[dict[str, Check]] = {}

    def __init__(self, *, enabled: bool = True, scale: float = 1.0, **values: Any) -> None:
        super().__init__()
        self.scale = finite_number(scale, "scale", self.where)
        self.enabled = bool(enabled)
        unknown = [key for key in values if key not in self.defaults]
        if unknown:
            raise TypeError(f"Effect.__init__() got an unexpected keyword argument {unknown[0]!r}")
        for key, default in self.defaults.items():
            check = self.checks.get(key, self.check)
            setattr(self, key, check(values.get(key, default), key, self.where))

    @staticmethod
    def check(value: Any, name: str, where: str) -> Any:
        """A parameter without an entry in :attr:`checks`: ``float(value)``."""
        return float(value)

    @property
    def where(self) -> str:
        """Where a bad parameter of this effect is reported: ``effect <name>``."""
        return f"effect {self.name}"

    def extra_repr(self) -> str:
        return f"enabled={self.enabled}, scale={self.scale}"

    def forward(self, x: Any) -> Tensor:
        """``scale`` times the effect's term at ``x`` (``w`` or a :class:`LoopState`); 0 if off."""
        if not self.enabled or self.scale == 0.0:
            return self._zeros(x)
        return self.scale * self._term(x)

    def force(self, x: Any) -> Tensor:  # pragma: no cover - abstract
        """The force at ``x`` (the subclass says its shape and units)."""
        raise NotImplementedError

    def _term(self, x: Any) -> Tensor:
        return self.force(x)

    def _zeros(self, x: Any) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


class StaticEffect(Effect):
    """A static z force F(w) in newtons. Subclasses implement :meth:`force`."""

    kind = "static"

    def _zeros(self, w: Tensor) -> Tensor:
        return torch.zeros(w.shape[:-1], dtype=w.dtype, device=w.device)


def parse_axes(axes: str | Iterable[str] | Iterable[int], where: str) -> tuple[int, ...]:
    """Axis indices from ``"all"``, one name (``"z"``), names or indices (0..5)."""
    if isinstance(axes, str):
        if axes == "all":
            return tuple(range(len(AXIS_NAMES)))
        items: list[Any] = [axes]
    else:
        try:
            items = list(axes)
        except TypeError:
            raise NapasError(
                f"{where}: axes must be 'all', a name or a list, got {axes!r}"
            ) from None
    out = []
    for item in items:
        if isinstance(item, str):
            if item not in AXIS_NAMES:
                raise NapasError(f"{where}: unknown axis {item!r}, expected one of {AXIS_NAMES}")
            out.append(AXIS_NAMES.index(item))
        elif (
            isinstance(item, (int, np.integer))
            and not isinstance(item, (bool, np.bool_))  # True is 1 to Python, not "y"
            and 0 <= int(item) < len(AXIS_NAMES)
        ):
            out.append(int(item))
        else:
            raise NapasError(f"{where}: bad axis {item!r}, expected a name of {AXIS_NAMES}")
    if not out:
        raise NapasError(f"{where}: no axes selected")
    return tuple(sorted(set(out)))


def parse_axis(axis: str | int, where: str) -> int:
    """Index of exactly one axis."""
    if axis == "all":
        raise NapasError(f"{where}: expected one axis of {AXIS_NAMES}, got 'all'")
    return parse_axes([axis], where)[0]


def axis_mask(axes: str | Iterable[str] | Iterable[int], where: str) -> Tensor:
    """(6,) float64 mask, 1 on ``axes`` (as :func:`parse_axes`) and 0 elsewhere: an effect
    on some axes multiplies its (B, T, 6) wrench by it."""
    mask = torch.zeros(len(AXIS_NAMES), dtype=DTYPE)
    mask[list(parse_axes(axes, where))] = 1.0
    return mask


def on_axis(values: Tensor, axis: str, like: Tensor) -> Tensor:
    """``values`` (B, T) on the column of ``axis`` (a name) of zeros shaped ``like``
    (B, T, 6): the wrench or pose error of an effect that acts on one axis."""
    index = torch.tensor([AXIS_NAMES.index(axis)])
    return torch.zeros_like(like).index_copy(-1, index, values.unsqueeze(-1))


def named_axes(value: Any, name: str, where: str) -> list[str]:
    """A parameter check: the axis names of ``value`` (as :func:`parse_axes`)."""
    return [AXIS_NAMES[i] for i in parse_axes(value, where)]


def named_axis(value: Any, name: str, where: str) -> str:
    """A parameter check: the name of exactly one axis (as :func:`parse_axis`)."""
    return AXIS_NAMES[parse_axis(value, where)]


def flag(value: Any, name: str, where: str) -> bool:
    """A parameter check: ``bool(value)``."""
    return bool(value)


def above(
    low: float, unit: str, *, inclusive: bool = False, convert: Check = finite_number
) -> Check:
    """A parameter check: ``convert``'s number, which must be ``> low`` (``>= low`` with
    ``inclusive``); the error names the bound and ``unit`` (e.g. ``" m"``)."""
    sign = ">=" if inclusive else ">"

    def check(value: Any, name: str, where: str) -> float:
        number = convert(value, name, where)
        if not (number >= low if inclusive else number > low):
            raise NapasError(f"{where}: {name} must be {sign} {low:g}{unit}, got {value}")
        return number

    return check


@dataclass(frozen=True)
class LoopState:
    """Closed-loop signals an effect sees (torch float64, axis order x, y, z, rx, ry, rz).

    Attributes:
        t: (T,) sample times [s].
        position: (B, T, 6) true translator pose q [m, rad].
        velocity: (B, T, 6) true velocity [m/s, rad/s].
        acceleration: (B, T, 6) mean acceleration over the previous sample interval,
            ``(v[k] - v[k-1]) / Ts`` (0 at the first sample: the stage rested before);
            the backward difference keeps an effect free of algebraic loops.
        command: (B, T, 6) commanded wrench ``u_fb + u_ff`` [N, N m].
        ts: sampling time [s].
    """

    t: Tensor
    position: Tensor
    velocity: Tensor
    acceleration: Tensor
    command: Tensor
    ts: float

    @property
    def batch(self) -> int:
        return int(self.position.shape[0])


class LoopEffect(Effect):
    """Common parts of dynamic and sensor effects: causality window, trainable parameters.

    A parameter without an entry in :attr:`checks` must be a finite number.
    """

    check = staticmethod(finite_number)

    def history_samples(self, ts: float) -> int:
        """Samples (including the current one) the effect needs to see at sampling time ``ts``."""
        return 1

    def trainable(self, *names: str) -> list[torch.nn.Parameter]:
        """Turn the named float parameters into ``nn.Parameter`` s (float64) and return them.

        Use it to fit an effect to a log with :func:`napas_gpt.sim.replay.replay`; the
        twin's effects keep plain floats (so ``twin.ground_truth()`` records them).
        """
        params = []
        for name in names:
            value = getattr(self, name, None)
            if isinstance(value, torch.nn.Parameter):
                params.append(value)
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise NapasError(f"effect {self.name}: {name!r} is not a float parameter")
            param = torch.nn.Parameter(torch.tensor(float(value), dtype=DTYPE))
            delattr(self, name)
            self.register_parameter(name, param)
            params.append(param)
        return params

    def _zeros(self, state: LoopState) -> Tensor:
        return torch.zeros_like(state.position)


class DynamicEffect(LoopEffect):
    """An additive wrench from the motion / commands. Subclasses implement :meth:`force`:
    the wrench (B, T, 6) [N, N m] at a :class:`LoopState`, causal in time (module docstring).
    """

    kind = "dynamic"


class SensorEffect(LoopEffect):
    """A measurement error from the true state. Subclasses implement :meth:`measurement_error`."""

    kind = "sensor"

    def measurement_error(self, state: LoopState) -> Tensor:  # pragma: no cover - abstract
        """Error added to the measured pose (B, T, 6) [m, rad]; causal in time."""
        raise NotImplementedError

    def _term(self, state: LoopState) -> Tensor:
        return self.measurement_error(state)
