r"""Candidate terms: the linear-in-parameters basis, and the fitted term as a loop plug-in.

A candidate is a named physical term with physical parameters, parametrised here for
fitting without any knowledge of how (or whether) a twin implements it: the gap package
never imports the twin package. It enters the loop in one of two places (``enters``):

``"force"``
    an extra plant input force/torque :math:`\Delta F` (T x 6, N / N m), added to the
    commanded wrench. Its equivalent force is the term itself.
``"measurement"``
    an extra error :math:`s` (T x 6, m / rad) on the measured pose ``q``; the controller
    acts on it. With :math:`y` the true pose, :math:`q = y + s`, and the equivalent force
    seen in a log is :math:`P^{-1} s = m\, \ddot s` (:mod:`napas_gpt.gap.equivalent_force`).

A candidate is linear in its *linear* parameters :math:`\theta` for fixed *nonlinear* ones
:math:`\eta` (the magnet pitch, the delay):

.. math:: \Delta F(\theta, \eta) = o(\eta) + \sum_i \theta_i\, \phi_i(\eta)

with basis columns :math:`\phi_i` (T x 6 each) and an optional fixed offset :math:`o` (the
delay term, whose gain is physically 1). :class:`Basis` holds them; the attribution fits
:math:`\theta` by least squares and :math:`\eta` by bounded 1-D searches.

One basis, two uses
-------------------
The fitted term is ``theta . basis`` in one torch plug-in class (:class:`LinearTerm`,
wrapped as a :class:`~napas_gpt.effects.DynamicEffect` or
:class:`~napas_gpt.effects.SensorEffect`) that the closed-loop simulator evaluates on its
:class:`~napas_gpt.effects.LoopState` -- whole trajectories, vectorised, differentiable in
``theta``:

* an *exogenous* candidate (``exogenous = True``: static terms of the pose, the sensor
  error) is evaluated once along the logged signals (:meth:`Candidate.basis`) and
  injected open loop, which is exact for terms of the reference, the measured pose and
  time;
* a *loop* candidate writes its basis once, :meth:`Candidate.loop_basis`, as a function of
  :class:`LoopSignals` (position, velocity, commanded wrench) that works on numpy arrays
  (the logged signals, for the fit) and on torch tensors (the simulator's state, for the
  re-simulation), so the fitted basis and the re-simulated term cannot drift apart.

Writing your own candidate
--------------------------
Subclass :class:`Candidate`, set ``name``, ``kind`` and ``enters``, implement
:meth:`Candidate.basis` (exogenous) or set ``exogenous = False`` and implement
:meth:`Candidate.loop_basis`, add :meth:`Candidate.basis_names` for readable names, and
list it in the ``gap.candidates`` config::

    gap:
      candidates:
        cable_slab:
          _target_: mylab.gap.CableSlab
          stiffness_guess: 120.0
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import DTYPE, DynamicEffect, LoopState, SensorEffect
from napas_gpt.errors import NapasError
from napas_gpt.gap.signals import Signals

Array = TypeVar("Array", np.ndarray, Tensor)

__all__ = [
    "ENTRY_POINTS",
    "GENERIC_KIND",
    "acting_axes",
    "Basis",
    "Candidate",
    "FittedCandidate",
    "LinearForce",
    "LinearSensorError",
    "LinearTerm",
    "LoopSignals",
    "exogenous_term",
    "place_columns",
    "place_offset",
    "period_search",
    "value_range",
]

#: The kind of the generic (nuisance) terms: reported as findings, never as effects.
GENERIC_KIND = "generic"

#: Where a term enters the loop: plant input force, or error on the measured pose.
ENTRY_POINTS = ("force", "measurement")
_N_AXES = len(AXIS_NAMES)


# --------------------------------------------------------------------------------------
# Basis
# --------------------------------------------------------------------------------------


@dataclass
class Basis:
    """Linear-in-parameters form of a candidate for fixed nonlinear parameters.

    ``term = offset + columns @ theta``; ``columns`` is (T, 6, p) (p may be 0), ``offset``
    (T, 6) or None, ``names`` the p linear parameter names.
    """

    columns: FloatArray
    names: list[str]
    offset: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.columns.ndim != 3 or self.columns.shape[1] != _N_AXES:
            raise NapasError(f"Basis: columns must be (T, 6, p), got {self.columns.shape}")
        if len(self.names) != self.columns.shape[2]:
            raise NapasError(f"Basis: {self.columns.shape[2]} columns but {len(self.names)} names")

    def evaluate(self, theta: Sequence[float]) -> FloatArray:
        """The term (T x 6) for linear parameters ``theta``."""
        out = np.tensordot(self.columns, np.asarray(theta, dtype=np.float64), axes=([2], [0]))
        if self.offset is not None:
            out = out + self.offset
        return out


@dataclass(frozen=True)
class LoopSignals:
    """What a loop candidate's basis reads: numpy (T, 6) on a log, torch (B, T, 6) in the loop.

    Attributes:
        position: pose [m, rad]: the measured one on a log, the simulated true one in the loop.
        velocity: its velocity [m/s, rad/s] (on a log: :attr:`Signals.velocity`).
        command: commanded wrench ``f_fb + f_ff`` [N, N m].
        fs: sample rate [Hz].
    """

    position: Any
    velocity: Any
    command: Any
    fs: float

    @classmethod
    def of_log(cls, signals: Signals) -> LoopSignals:
        return cls(signals.q, signals.velocity, signals.f_cmd, signals.fs)

    @classmethod
    def of_state(cls, state: LoopState, fs: float) -> LoopSignals:
        return cls(state.position, state.velocity, state.command, fs)


def place_columns(like: Array, entries: Sequence[tuple[int, Array]]) -> Array:
    """Basis columns (..., T, 6, p) from ``entries`` ``[(axis, column (..., T)), ...]``.

    Column ``i`` is ``entries[i][1]`` on axis ``entries[i][0]`` and zero on the other
    axes; ``like`` (..., T, 6) gives the shape and the array type (numpy or torch).
    """
    if isinstance(like, Tensor):
        zero = torch.zeros_like(like[..., 0])
        if not entries:
            return like.new_zeros(like.shape + (0,))
        cols = [
            torch.stack([c if j == a else zero for j in range(_N_AXES)], -1) for a, c in entries
        ]
        return torch.stack(cols, -1)
    out = np.zeros(like.shape + (len(entries),))
    for i, (a, c) in enumerate(entries):
        out[..., a, i] = c
    return out


def place_offset(values: Array, axes: Sequence[int]) -> Array:
    """``values`` (..., T, 6) on ``axes``, zero on the others (numpy or torch)."""
    mask = np.zeros(_N_AXES)
    mask[list(axes)] = 1.0
    if isinstance(values, Tensor):
        return values * torch.as_tensor(mask, dtype=values.dtype)
    return values * mask


def value_range(value: Sequence[float], where: str, name: str) -> tuple[float, float]:
    """``(low, high)`` from a two-element range, finite with low < high, or NapasError."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise NapasError(f"{where}: {name} must be [low, high], got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise NapasError(f"{where}: {name} must be finite with low < high, got {value!r}")
    return lo, hi


def period_search(
    fixed: float | None, search: Sequence[float], harmonics: int, where: str, name: str
) -> tuple[float | None, tuple[float, float], int]:
    """A periodic basis' spatial period: ``fixed`` [m] (None: searched in ``search``) and
    its number of ``harmonics``, checked (positive period and range, >= 1 harmonic)."""
    period = None if fixed is None else float(fixed)
    if period is not None and not period > 0:
        raise NapasError(f"{where}: {name} must be > 0 m, got {fixed}")
    low_high = value_range(search, where, f"{name}_range")
    if low_high[0] <= 0:
        raise NapasError(f"{where}: {name}_range must be > 0 m, got {search}")
    if int(harmonics) < 1:
        raise NapasError(f"{where}: harmonics must be >= 1, got {harmonics}")
    return period, low_high, int(harmonics)


# --------------------------------------------------------------------------------------
# Candidate base
# --------------------------------------------------------------------------------------


class Candidate:
    """A named physical term with parameters, fitted to a log (see module docstring).

    Class attributes:
        name: the library name (``magnet_pitch_ripple``, ...).
        kind: ``static`` (force from the pose w), ``dynamic`` (force from motion or
            commands) or ``sensor`` (measurement error).
        enters: ``force`` or ``measurement``.
        exogenous: evaluated once along the logged signals (True), or in the loop on the
            simulator's state (False: implement :meth:`loop_basis`).
        nonnegative: basis names whose fitted value physics requires to be >= 0 (a
            passive damping cannot feed energy in); the selection fits them under that
            constraint (:func:`napas_gpt.gap.forward.physical_fit`).
        optional: basis names of shape terms that stay in the final fit only where the
            logs identify them (>= 2 standard errors from 0); elsewhere they are held at 0
            (:func:`napas_gpt.gap.selection.final_fit`).
    """

    name: ClassVar[str] = "candidate"
    kind: ClassVar[str] = "static"
    enters: ClassVar[str] = "force"
    exogenous: ClassVar[bool] = True
    nonnegative: ClassVar[tuple[str, ...]] = ()
    optional: ClassVar[tuple[str, ...]] = ()

    def __init__(self, *, enabled: bool = True, name: str | None = None) -> None:
        self.enabled = bool(enabled)
        if name is not None:
            self.name = str(name)  # type: ignore[misc]
        if self.enters not in ENTRY_POINTS:
            raise NapasError(
                f"candidate {self.name}: enters must be one of {ENTRY_POINTS}, got {self.enters!r}"
            )

    @property
    def where(self) -> str:
        """Where a bad setting of this candidate is reported: ``candidate <name>``."""
        return f"candidate {self.name}"

    # -- to implement ------------------------------------------------------------------
    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        """Search ranges of the nonlinear parameters (empty: purely linear)."""
        return {}

    def nonlinear_grid(self, name: str) -> FloatArray:
        """Coarse grid for the 1-D search of ``name`` (refined by a bounded search)."""
        lo, hi = self.nonlinear_bounds()[name]
        return np.linspace(lo, hi, 33)

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        """The term's linear basis on the logged signals for fixed nonlinear parameters.

        A loop candidate gets it from :meth:`loop_basis` on the logged signals.
        """
        if self.exogenous:
            raise NotImplementedError
        columns, offset = self.loop_basis(LoopSignals.of_log(signals), nonlinear)
        return Basis(columns, self.basis_names(nonlinear), offset)

    def loop_basis(
        self, signals: LoopSignals, nonlinear: Mapping[str, float]
    ) -> tuple[Any, Any | None]:
        """``(columns (..., T, 6, p), offset (..., T, 6) or None)`` of a loop candidate.

        Must work on numpy arrays and torch tensors alike (:func:`place_columns`) and be
        causal: sample ``k`` may depend on samples ``<= k`` only.
        """
        raise NotImplementedError

    def history_samples(self, nonlinear: Mapping[str, float], fs: float) -> int:
        """Samples (including the current one) :meth:`loop_basis` needs to see."""
        return 1

    def parameters(self, theta: Sequence[float], nonlinear: Mapping[str, float]) -> dict:
        """Readable physical parameters from the fitted values."""
        names = self.basis_names(nonlinear)
        out: dict[str, float] = {k: float(v) for k, v in nonlinear.items()}
        out.update({n: float(v) for n, v in zip(names, theta)})
        return out

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return []

    @property
    def cache_key(self) -> str:
        """What the fits cache this candidate's blocks under (its name; a restricted copy,
        :class:`OnAxes`, adds its axes)."""
        return self.name

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, kind={self.kind!r})"


class OnAxes(Candidate):
    """``inner`` acting on ``axes`` only, with the columns named in ``zero`` held at 0: its
    columns and offset are zero on the other axes and those columns are zero everywhere,
    so their parameters fit to 0.

    The selection accepts a named effect on the axes where it passes its rules (an eddy
    drag on x and y): left on the others, its columns there would fit whatever is left of
    another axis' gap (the learned map's error on z, through the measured z velocity).
    ``zero`` holds the parameters whose sign constraint is active (a damping that would
    fit negative: :func:`napas_gpt.gap.forward.physical_fit`).
    """

    def __init__(self, inner: Candidate, axes: Sequence[int], zero: Sequence[str] = ()) -> None:
        if isinstance(inner, OnAxes):
            # Restricting a restricted copy: one wrapper, the intersection of both.
            axes = sorted(set(int(a) for a in axes) & set(inner.axes))
            zero = tuple(inner.zero) + tuple(z for z in zero if z not in inner.zero)
            inner = inner.inner
        self.inner = inner
        self.axes = tuple(sorted(int(a) for a in axes))
        self.zero = tuple(str(z) for z in zero)
        self.name = inner.name  # type: ignore[misc]
        self.kind = inner.kind  # type: ignore[misc]
        self.enters = inner.enters  # type: ignore[misc]
        self.exogenous = inner.exogenous  # type: ignore[misc]
        self.nonnegative = inner.nonnegative  # type: ignore[misc]
        self.optional = inner.optional  # type: ignore[misc]
        self.enabled = inner.enabled
        self._mask = np.zeros(_N_AXES)
        self._mask[list(self.axes)] = 1.0

    def __getattr__(self, attr: str) -> Any:
        # Everything else (settings, findings, helpers) is the inner candidate's.
        if attr == "inner":
            raise AttributeError(attr)
        return getattr(self.inner, attr)

    @property
    def cache_key(self) -> str:
        zero = f"-{','.join(self.zero)}" if self.zero else ""
        return f"{self.inner.cache_key}@{''.join(str(a) for a in self.axes)}{zero}"

    def _masked(self, values: Any, names: Sequence[str] | None = None) -> Any:
        """``values`` masked to the axes; with ``names`` they are columns (..., 6, p)."""
        if names is None:
            mask = self._mask
        else:
            mask = np.outer(self._mask, [0.0 if n in self.zero else 1.0 for n in names])
        if isinstance(values, Tensor):
            return values * torch.as_tensor(mask, dtype=values.dtype)
        return values * mask

    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        return self.inner.nonlinear_bounds()

    def nonlinear_grid(self, name: str) -> FloatArray:
        return self.inner.nonlinear_grid(name)

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        b = self.inner.basis(signals, nonlinear)
        offset = None if b.offset is None else self._masked(b.offset)
        return Basis(self._masked(b.columns, b.names), b.names, offset)

    def loop_basis(
        self, signals: LoopSignals, nonlinear: Mapping[str, float]
    ) -> tuple[Any, Any | None]:
        columns, offset = self.inner.loop_basis(signals, nonlinear)
        names = self.inner.basis_names(nonlinear)
        return self._masked(columns, names), (None if offset is None else self._masked(offset))

    def history_samples(self, nonlinear: Mapping[str, float], fs: float) -> int:
        return self.inner.history_samples(nonlinear, fs)

    def parameters(self, theta: Sequence[float], nonlinear: Mapping[str, float]) -> dict:
        return self.inner.parameters(theta, nonlinear)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return self.inner.basis_names(nonlinear)


def acting_axes(cand: Candidate) -> list[int]:
    """The axes a candidate may act on: a restricted copy's (:class:`OnAxes`), else all six."""
    return list(cand.axes) if isinstance(cand, OnAxes) else list(range(_N_AXES))


# --------------------------------------------------------------------------------------
# The fitted term as a loop plug-in
# --------------------------------------------------------------------------------------


class LinearTerm(nn.Module):
    r"""``theta . basis + offset`` (B, T, 6) on the simulator's loop state.

    Either *exogenous* (``columns`` (T, 6, p) and ``offset`` (T, 6) computed once on the
    log; the state's sample times select the rows) or *in the loop* (``basis`` maps
    :class:`LoopSignals` of the state to columns and offset). ``theta`` is an
    ``nn.Parameter`` (no gradient unless switched on with ``requires_grad_``), so a
    replay is differentiable in it.
    """

    def __init__(
        self,
        name: str,
        theta: Any,
        fs: float,
        *,
        basis: Callable[[LoopSignals], tuple[Any, Any]] | None = None,
        columns: Any = None,
        offset: Any = None,
        history: int = 1,
    ) -> None:
        super().__init__()
        self.name = name
        self.fs = float(fs)
        self.history = max(int(history), 1)
        self.theta = nn.Parameter(
            torch.as_tensor(np.asarray(theta, dtype=np.float64), dtype=DTYPE).reshape(-1),
            requires_grad=False,
        )
        self._basis = basis
        self.columns = None if columns is None else torch.as_tensor(columns, dtype=DTYPE)
        self.offset = None if offset is None else torch.as_tensor(offset, dtype=DTYPE)
        if basis is None and self.columns is None:
            raise NapasError(f"term {name}: needs a basis function or precomputed columns")

    def forward(self, state: LoopState) -> Tensor:
        if self._basis is None:
            assert self.columns is not None
            # The state covers the whole run (fixed point) or a window (dense fallback);
            # its sample times give the log rows.
            rows = torch.round(state.t * self.fs).long().clamp(0, self.columns.shape[0] - 1)
            out = self.columns[rows] @ self.theta
            if self.offset is not None:
                out = out + self.offset[rows]
            return out.expand(state.batch, -1, -1)
        columns, offset = self._basis(LoopSignals.of_state(state, self.fs))
        out = columns @ self.theta
        return out if offset is None else out + offset


class _TermPlugIn:
    """What both plug-in kinds share: a :class:`LinearTerm`, its name and causal window."""

    def __init__(self, term: LinearTerm) -> None:
        super().__init__()  # the effect base (enabled, scale 1)
        self.term = term
        self.name = term.name

    def history_samples(self, ts: float) -> int:
        return self.term.history


class LinearForce(_TermPlugIn, DynamicEffect):
    """A fitted force candidate as a simulator plug-in (:class:`LinearTerm`)."""

    def force(self, state: LoopState) -> Tensor:
        return self.term(state)


class LinearSensorError(_TermPlugIn, SensorEffect):
    """A fitted measurement-error candidate as a simulator plug-in (:class:`LinearTerm`)."""

    def measurement_error(self, state: LoopState) -> Tensor:
        return self.term(state)


def _plug_in(term: LinearTerm, enters: str) -> LinearForce | LinearSensorError:
    if enters not in ENTRY_POINTS:
        raise NapasError(f"term {term.name}: enters must be one of {ENTRY_POINTS}, got {enters!r}")
    return LinearForce(term) if enters == "force" else LinearSensorError(term)


def exogenous_term(
    name: str, enters: str, values: Any, fs: float
) -> LinearForce | LinearSensorError:
    """A fixed signal (T x 6) along the log as a plug-in: a known force or sensor error."""
    values = np.asarray(values, dtype=np.float64)
    columns = np.zeros(values.shape + (0,))
    return _plug_in(LinearTerm(name, [], fs, columns=columns, offset=values), enters)


@dataclass
class FittedCandidate:
    """A candidate with its fitted linear and nonlinear parameters."""

    candidate: Candidate
    theta: FloatArray
    nonlinear: dict[str, float] = field(default_factory=dict)
    #: Standard errors of ``theta`` (same order), None if not computed.
    theta_std: FloatArray | None = None

    @property
    def name(self) -> str:
        return self.candidate.name

    def parameters(self) -> dict[str, float]:
        return self.candidate.parameters(self.theta, self.nonlinear)

    def parameter_std(self) -> dict[str, float]:
        """Standard error of each linear parameter, by its basis name ({} if unknown)."""
        if self.theta_std is None:
            return {}
        names = self.candidate.basis_names(self.nonlinear)
        return {n: float(v) for n, v in zip(names, self.theta_std)}

    def effect(self, signals: Signals) -> LinearForce | LinearSensorError:
        """The fitted term as a simulator plug-in for the log of ``signals``."""
        cand, nl = self.candidate, dict(self.nonlinear)
        if cand.exogenous:
            basis = cand.basis(signals, nl)
            term = LinearTerm(
                cand.name, self.theta, signals.fs, columns=basis.columns, offset=basis.offset
            )
        else:
            term = LinearTerm(
                cand.name,
                self.theta,
                signals.fs,
                basis=lambda view: cand.loop_basis(view, nl),
                history=cand.history_samples(nl, signals.fs),
            )
        return _plug_in(term, cand.enters)
