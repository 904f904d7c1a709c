"""User-facing errors.

Every problem caused by the user's input or configuration is raised as a
:class:`NapasError` whose message is one line naming *what* is wrong and *where*
(file, key, row). Entry scripts catch it, print the line and exit with code 2, so a
user never sees a deep traceback for bad input.
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])


class NapasError(ValueError):
    """A one-line, user-actionable error (bad input, bad config, bad file)."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class LoopDiverged(NapasError):
    """The simulated closed loop ran away: the controller is unstable with that plant
    (a caller that re-simulates fitted terms can report this instead of stopping);
    ``axes``: the names of the axes whose tracking error ran away."""

    def __init__(self, message: str, axes: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.axes = tuple(axes)


def exit_on_user_error(func: F) -> F:
    """Decorate a script's ``main``: print a :class:`NapasError` as one line and exit 2."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except NapasError as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)

    return wrapper  # type: ignore[return-value]


def _number(value: Any, name: str, where: str, kind: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise NapasError(f"{where}: {name} must be {kind}, got {value!r}") from None


def finite_number(value: Any, name: str, where: str) -> float:
    """``float(value)`` if finite, else a one-line NapasError naming ``name`` and ``where``."""
    number = _number(value, name, where, "a number")
    if not math.isfinite(number):
        raise NapasError(f"{where}: {name} must be finite, got {value!r}")
    return number


def positive_number(value: Any, name: str, where: str) -> float:
    """``float(value)`` if finite and > 0, else a one-line NapasError."""
    number = _number(value, name, where, "a positive number")
    if not math.isfinite(number) or number <= 0.0:
        raise NapasError(f"{where}: {name} must be positive and finite, got {value!r}")
    return number


def nonnegative_number(value: Any, name: str, where: str) -> float:
    """``float(value)`` if finite and >= 0, else a one-line NapasError."""
    number = _number(value, name, where, "a number >= 0")
    if not math.isfinite(number) or number < 0.0:
        raise NapasError(f"{where}: {name} must be >= 0 and finite, got {value!r}")
    return number


def six_numbers(
    values: Any,
    name: str,
    where: str,
    check: Callable[[Any, str, str], float] = nonnegative_number,
) -> tuple[float, ...]:
    """Six numbers, one per axis (x, y, z and the three rotations), each passing ``check``
    (default: finite and >= 0, as a standard deviation); else a one-line NapasError."""
    try:
        items = list(values)
    except TypeError:
        items = None
    if items is None or len(items) != 6:
        raise NapasError(f"{where}: {name} must be a list of 6 numbers, got {values!r}")
    return tuple(check(v, f"{name}[{i}]", where) for i, v in enumerate(items))


def whole_number(value: Any, name: str, where: str) -> int:
    """A whole number >= 0 (a seed, a count): numpy's generators refuse negative seeds, and
    a fractional one would be truncated silently; else a one-line NapasError."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not (math.isfinite(number) and number >= 0 and number == int(number)):
        raise NapasError(f"{where}: {name} must be a whole number >= 0, got {value!r}")
    return int(number)
