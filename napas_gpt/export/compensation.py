r"""The compensation feedforward: wrench terms that are monomials of the known reference.

Some effects the gap diagnosis finds act through the motion or the commands, and their
force is (to first order) a function of the reference alone: commutation crosstalk from
the in-plane feedforward forces, eddy-current drag and lift from the reference velocity,
an actuator delay (advance the feedforward by ``tau``: ``m tau jerk_ref``), a gain error
(scale the feedforward). A :class:`CompensationSpec` holds them as a list of terms

.. math::
    u_{comp,a}(r) = \mathrm{clip}\Big(\sum_{k: a_k = a} c_k \prod_s r_s^{p_{ks}},
    \ \pm \mathrm{clamp}_a\Big)

with ``r`` the 24 reference signals :data:`REF_SIGNALS` (pose, velocity, acceleration and
jerk of the axes x, y, z, rx, ry, rz, in that block order; SI units: m, m/s, m/s^2, m/s^3
and rad, rad/s, ...), ``a_k`` the target axis, ``c_k`` the coefficient (the units that
make the term N or N m) and ``p_ks`` small integer powers (a term with no factor is a
constant). One evaluator covers every effect; the effect-to-term physics lives with whoever
builds the spec (:mod:`napas_gpt.sim.compensation`, :mod:`napas_gpt.gap.compensation`).
Corrections with more detail than a monomial (the learned map's error along a path) are
lookup tables in two reference signals (:mod:`napas_gpt.export.compensation_table`),
added to the terms' sum before the clip.

Out-of-domain rule (as the GP predictor's box): the spec records the box
``[ref_low, ref_high]`` of the reference signals seen in the diagnosed log; a sample is
flagged when a signal that some term uses lies outside it, or when any signal is
non-finite (that row's output is 0: a NaN never reaches the actuator). Terms fitted on one
log extrapolate badly in speed (``v^2`` lift) or acceleration: treat the flag as "the
fit was not made here".

Effects that a feedforward cannot correct (sensor errors: the controller follows the
erroneous measurement whatever force is applied) are listed in ``not_compensable`` with
the reason, so the exported artifact says what it leaves out.

:func:`reference_compensation` is the literal (slow, per-term ``pow``) torch evaluator
that every exported format is checked against; :class:`CompensationModule` is the fast,
scriptable / exportable form used by the artifacts.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation_table import (
    CompensationTable,
    check_table,
    flat_tables,
    spec_entry,
    table_value,
)

__all__ = [
    "COMPENSATION_FORMAT",
    "MAX_DEGREE",
    "REF_SIGNALS",
    "REF_UNITS",
    "CompensationModule",
    "CompensationSpec",
    "CompensationTable",
    "CompensationTerm",
    "check_box",
    "reference_compensation",
    "signal_box",
]

_DERIVATIVES = ("pos", "vel", "acc", "jerk")
REF_SIGNALS: tuple[str, ...] = tuple(f"{d}_{a}" for d in _DERIVATIVES for a in AXIS_NAMES)
"""The 24 reference signals, in the order of the evaluator's input ``ref`` (B, 24)."""
_TRANSLATION_UNITS = ("m", "m/s", "m/s^2", "m/s^3")
_ROTATION_UNITS = ("rad", "rad/s", "rad/s^2", "rad/s^3")
REF_UNITS: tuple[str, ...] = tuple(
    (_TRANSLATION_UNITS if a in ("x", "y", "z") else _ROTATION_UNITS)[i]
    for i in range(len(_DERIVATIVES))
    for a in AXIS_NAMES
)
N_REF = len(REF_SIGNALS)
N_AXES = len(AXIS_NAMES)
MAX_DEGREE = 4
"""Largest total degree of a term's monomial."""
COMPENSATION_FORMAT = "napas_gpt.compensation_spec"
COMPENSATION_VERSION = 2
"""2 adds ``tables`` (:mod:`napas_gpt.export.compensation_table`); version 1 files still read."""
_READABLE_VERSIONS = (1, 2)
_ONE = N_REF  # index of the constant 1 appended to ref in the fast evaluator
_TERM_FIELDS = {"axis", "coefficient", "monomial", "effect", "note"}


@dataclass
class CompensationTerm:
    """One term ``axis += coefficient * prod_s ref_s ** monomial[s]``.

    Attributes:
        axis: target axis name (x, y, z, rx, ry, rz).
        coefficient: the term's coefficient [N or N m per unit of the monomial].
        monomial: reference signal name -> integer power >= 1 (empty: a constant).
        effect: the diagnosed effect the term compensates (provenance).
        note: what the coefficient is made of, e.g. ``-k_x m_x``.
    """

    axis: str
    coefficient: float
    monomial: dict[str, int] = field(default_factory=dict)
    effect: str = ""
    note: str = ""

    def label(self) -> str:
        factors = " * ".join(f"{s}^{p}" if p != 1 else s for s, p in self.monomial.items())
        return f"{self.effect or 'term'}: {self.axis} += {self.coefficient:.6g}" + (
            f" * {factors}" if factors else ""
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "axis": self.axis,
            "coefficient": float(self.coefficient),
            "monomial": {str(k): int(v) for k, v in self.monomial.items()},
            "effect": self.effect,
            "note": self.note,
        }


def _check_term(i: int, term: Any) -> CompensationTerm:
    """A validated copy of term ``i`` (a :class:`CompensationTerm` or its dict)."""
    term, where = spec_entry(term, CompensationTerm, _TERM_FIELDS, f"compensation term {i}")
    coef = term.coefficient
    if isinstance(coef, bool) or not isinstance(coef, (int, float, np.floating, np.integer)):
        raise NapasError(f"{where}: coefficient must be a number, got {coef!r}")
    if not math.isfinite(float(coef)):
        raise NapasError(f"{where}: coefficient is not finite ({coef})")
    if not isinstance(term.monomial, dict):
        raise NapasError(f"{where}: monomial must be a dict signal -> power, got {term.monomial!r}")
    monomial: dict[str, int] = {}
    for signal, power in term.monomial.items():
        if signal not in REF_SIGNALS:
            raise NapasError(
                f"{where}: signal {signal!r} is not a reference signal"
                f" (pos|vel|acc|jerk _ x|y|z|rx|ry|rz)"
            )
        if isinstance(power, bool) or not isinstance(power, (int, np.integer)) or power < 1:
            raise NapasError(f"{where}: power of {signal} must be an integer >= 1, got {power!r}")
        monomial[str(signal)] = int(power)
    if sum(monomial.values()) > MAX_DEGREE:
        raise NapasError(f"{where}: total degree {sum(monomial.values())} > {MAX_DEGREE}")
    return CompensationTerm(term.axis, float(coef), monomial, str(term.effect), str(term.note))


def _vector(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        arr = np.array(value.detach().cpu() if isinstance(value, Tensor) else value, np.float64)
    except (TypeError, ValueError) as err:
        raise NapasError(f"compensation spec field {name} is not numeric ({err})") from None
    if arr.shape != shape:
        raise NapasError(f"compensation spec field {name} must have shape {shape}, got {arr.shape}")
    return arr


def check_box(low: np.ndarray, high: np.ndarray, names: Sequence[str], what: str) -> None:
    """One-line NapasError ``"<what> <name> (<low> > <high>)"`` at the first entry of a box
    with ``low > high`` (the predictor's domain and the compensation's signal box)."""
    bad = np.flatnonzero(low > high)
    if bad.size:
        i = int(bad[0])
        raise NapasError(f"{what} {names[i]} ({low[i]} > {high[i]})")


@dataclass
class CompensationSpec:
    """Compensation terms, their reference domain and clamp (module docstring).

    Attributes:
        terms: the :class:`CompensationTerm` list (may be empty).
        ref_low, ref_high: (24,) box of the reference signals seen in the diagnosed log.
        clamp: (6,) bound on ``|u_comp|`` per axis [N, N m] (> 0).
        not_compensable: ``[{"effect": ..., "reason": ...}]``, diagnosed effects left out.
        metadata: JSON-able dict (source, masses used, ...).
        tables: :class:`~napas_gpt.export.compensation_table.CompensationTable` list, added
            to the terms before the clamp; a sample in a table cell without fitted data is
            out of the domain.
    """

    terms: list[CompensationTerm]
    ref_low: np.ndarray
    ref_high: np.ndarray
    clamp: np.ndarray
    not_compensable: list[dict[str, str]] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    tables: list[CompensationTable] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("terms", "tables"):
            if not isinstance(getattr(self, name), (list, tuple)):
                raise NapasError(
                    f"compensation spec {name} must be a list, got {type(getattr(self, name))}"
                )
        self.terms = [_check_term(i, t) for i, t in enumerate(self.terms)]
        self.tables = [check_table(i, t, REF_SIGNALS) for i, t in enumerate(self.tables)]
        self.ref_low = _vector(self.ref_low, (N_REF,), "ref_low")
        self.ref_high = _vector(self.ref_high, (N_REF,), "ref_high")
        self.clamp = _vector(self.clamp, (N_AXES,), "clamp")
        self.not_compensable = [dict(e) for e in self.not_compensable]
        self.validate()

    def validate(self) -> None:
        """Finite box with low <= high, clamp > 0, JSON metadata; else one-line NapasError."""
        for name in ("ref_low", "ref_high", "clamp"):
            if not np.isfinite(getattr(self, name)).all():
                raise NapasError(f"compensation spec field {name} has a non-finite value")
        check_box(
            self.ref_low, self.ref_high, REF_SIGNALS, "compensation spec ref_low > ref_high for"
        )
        if not (self.clamp > 0).all():
            raise NapasError(f"compensation spec clamp must be > 0 on every axis, got {self.clamp}")
        for i, entry in enumerate(self.not_compensable):
            if set(entry) != {"effect", "reason"} or not all(
                isinstance(v, str) for v in entry.values()
            ):
                raise NapasError(
                    f"compensation spec not_compensable[{i}] must be {{effect, reason}} strings"
                )
        try:
            json.dumps(self.metadata, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise NapasError(f"compensation spec metadata is not JSON-able ({err})") from None

    # ------------------------------------------------------------------ derived arrays
    @property
    def used(self) -> np.ndarray:
        """(24,) bool: the signals some term or table uses (the ones the domain rule checks)."""
        mask = np.zeros(N_REF, dtype=bool)
        for term in self.terms:
            mask[[REF_SIGNALS.index(s) for s in term.monomial]] = True
        for table in self.tables:
            mask[[REF_SIGNALS.index(s) for s in table.signals]] = True
        return mask

    def factor_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(axis (K,), coefficient (K,), factors (K, F))``: each term's monomial as F
        indices into ``[ref, 1]`` (a power p repeats its signal p times, padded with the
        constant 1 at index 24); ``F = max(1, largest degree)``."""
        width = max([1] + [sum(t.monomial.values()) for t in self.terms])
        factors = np.full((len(self.terms), width), _ONE, dtype=np.int64)
        for k, term in enumerate(self.terms):
            idx = [REF_SIGNALS.index(s) for s, p in term.monomial.items() for _ in range(p)]
            factors[k, : len(idx)] = idx
        axis = np.array([AXIS_NAMES.index(t.axis) for t in self.terms], dtype=np.int64)
        coef = np.array([t.coefficient for t in self.terms], dtype=np.float64)
        return axis, coef, factors

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (lists, floats, strings): for meta.json and ``torch.save``."""
        return {
            "format": COMPENSATION_FORMAT,
            "format_version": COMPENSATION_VERSION,
            "ref_signals": list(REF_SIGNALS),
            "ref_units": list(REF_UNITS),
            "output": "wrench added to the feedforward [N, N m], axes " + ", ".join(AXIS_NAMES),
            "terms": [t.to_dict() for t in self.terms],
            "ref_low": self.ref_low.tolist(),
            "ref_high": self.ref_high.tolist(),
            "clamp": self.clamp.tolist(),
            "not_compensable": [dict(e) for e in self.not_compensable],
            "metadata": json.loads(json.dumps(self.metadata)),
            "tables": [t.to_dict() for t in self.tables],
        }

    @classmethod
    def from_dict(cls, data: Any) -> CompensationSpec:
        """Inverse of :meth:`to_dict`; format, version and signal layout are checked."""
        if not isinstance(data, dict):
            raise NapasError(f"compensation spec must be a dict, got {type(data).__name__}")
        if data.get("format") != COMPENSATION_FORMAT:
            raise NapasError(
                f"compensation spec has format {data.get('format')!r},"
                f" expected {COMPENSATION_FORMAT!r}"
            )
        if data.get("format_version") not in _READABLE_VERSIONS:
            raise NapasError(
                f"compensation spec has format_version {data.get('format_version')!r};"
                f" this napas_gpt reads {list(_READABLE_VERSIONS)}"
            )
        if list(data.get("ref_signals", [])) != list(REF_SIGNALS):
            raise NapasError(
                f"compensation spec ref_signals {data.get('ref_signals')!r} are not {REF_SIGNALS}"
            )
        try:
            return cls(
                terms=list(data["terms"]),
                ref_low=data["ref_low"],
                ref_high=data["ref_high"],
                clamp=data["clamp"],
                not_compensable=list(data.get("not_compensable", [])),
                metadata=dict(data.get("metadata", {})),
                tables=list(data.get("tables", [])),
            )
        except KeyError as err:
            raise NapasError(f"compensation spec is missing field {err}") from None


def signal_box(ref: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` (24,): per-signal min and max of the finite rows of ``ref`` (N, 24)."""
    arr = reference_rows(ref, "signal_box")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.any():
        raise NapasError("signal_box: the reference has no finite row")
    return arr[finite].min(axis=0), arr[finite].max(axis=0)


def reference_rows(ref: Any, what: str) -> np.ndarray:
    """``ref`` as a C-contiguous float64 (B, 24) array; a NapasError naming ``what`` else."""
    arr = np.ascontiguousarray(
        np.asarray(ref.detach().cpu() if isinstance(ref, Tensor) else ref, dtype=np.float64)
    )
    if arr.ndim != 2 or arr.shape[1] != N_REF:
        raise NapasError(f"{what} expects reference signals of shape (B, {N_REF}), got {arr.shape}")
    return arr


def reference_compensation(spec: CompensationSpec, ref: Any) -> tuple[Tensor, Tensor]:
    """Literal evaluation ``(u_comp (B, 6), out_of_domain (B,))`` (module docstring).

    Float64 torch, one ``pow`` per factor and term, summed in term order: the parity
    reference of every exported format. Differentiable in ``ref`` when it requires grad.
    """
    r = torch.as_tensor(ref, dtype=torch.float64)
    if r.dim() != 2 or r.shape[1] != N_REF:
        raise NapasError(
            f"compensation expects reference signals (B, {N_REF}), got {tuple(r.shape)}"
        )
    out = [torch.zeros(r.shape[0], dtype=torch.float64) for _ in range(N_AXES)]
    for term in spec.terms:
        value = torch.full((r.shape[0],), term.coefficient, dtype=torch.float64)
        for signal, power in term.monomial.items():
            value = value * r[:, REF_SIGNALS.index(signal)] ** power
        a = AXIS_NAMES.index(term.axis)
        out[a] = out[a] + value
    finite = torch.isfinite(r).all(dim=1)
    unsupported = torch.zeros(r.shape[0], dtype=torch.bool)
    for table in spec.tables:
        s1, s2 = (torch.where(finite, r[:, REF_SIGNALS.index(s)], 0.0) for s in table.signals)
        value, bad = table_value(table, s1, s2)
        a = AXIS_NAMES.index(table.axis)
        out[a] = out[a] + value
        unsupported = unsupported | bad
    clamp = torch.as_tensor(spec.clamp)
    y = torch.maximum(torch.minimum(torch.stack(out, dim=1), clamp), -clamp)
    y = torch.where(finite[:, None], y, torch.zeros_like(y))
    used = torch.as_tensor(spec.used)
    low, high = torch.as_tensor(spec.ref_low), torch.as_tensor(spec.ref_high)
    outside = (((r < low) | (r > high)) & used).any(dim=1)
    return y, outside | unsupported | ~finite


class CompensationModule(nn.Module):
    """Fast float64 evaluator of a :class:`CompensationSpec` (scriptable, exportable).

    ``forward(ref) -> (u_comp (B, 6), out_of_domain (B,))`` for ``ref`` (B, 24): the
    monomials are gathered from ``[ref, 1]`` (:meth:`CompensationSpec.factor_table`) and
    multiplied, then one matmul with the one-hot axis matrix scaled by the coefficients;
    each table adds its bilinear value, gathered from the flat node arrays
    (:func:`~napas_gpt.export.compensation_table.flat_tables`; its per-table constants are
    Python lists, so TorchScript and torch.export see them as constants).
    """

    def __init__(self, spec: CompensationSpec) -> None:
        super().__init__()
        axis, coef, factors = spec.factor_table()
        mix = np.zeros((len(coef), N_AXES))
        mix[np.arange(len(coef)), axis] = coef
        self.register_buffer("factors", torch.as_tensor(factors))
        self.register_buffer("mix", torch.as_tensor(mix))
        self.register_buffer("ref_low", torch.as_tensor(spec.ref_low))
        self.register_buffer("ref_high", torch.as_tensor(spec.ref_high))
        self.register_buffer("used", torch.as_tensor(spec.used))
        self.register_buffer("clamp", torch.as_tensor(spec.clamp))
        flat = flat_tables(spec.tables, REF_SIGNALS)
        self.n_tables = len(spec.tables)
        # One padding entry when there is no table: TorchScript cannot type an empty list.
        pad = self.n_tables == 0
        self.tab_axis = [0] if pad else [int(a) for a in flat["axis"]]
        self.tab_s1 = [0] if pad else [int(s) for s in flat["signal"][:, 0]]
        self.tab_s2 = [0] if pad else [int(s) for s in flat["signal"][:, 1]]
        self.tab_o1 = [0.0] if pad else [float(v) for v in flat["origin"][:, 0]]
        self.tab_o2 = [0.0] if pad else [float(v) for v in flat["origin"][:, 1]]
        self.tab_h1 = [1.0] if pad else [float(v) for v in flat["step"][:, 0]]
        self.tab_h2 = [1.0] if pad else [float(v) for v in flat["step"][:, 1]]
        self.tab_n1 = [2] if pad else [int(n) for n in flat["size"][:, 0]]
        self.tab_n2 = [2] if pad else [int(n) for n in flat["size"][:, 1]]
        self.tab_offset = [0] if pad else [int(o) for o in flat["offset"]]
        self.register_buffer("tab_values", torch.as_tensor(flat["values"]))
        self.register_buffer(
            "tab_missing", torch.as_tensor((~flat["supported"]).astype(np.float64))
        )
        self.register_buffer("eye", torch.eye(6, dtype=torch.float64))

    def _tables(self, ref: Tensor, finite: Tensor) -> tuple[Tensor, Tensor]:
        """``(sum of the tables (B, 6), a corner unsupported (B,))`` of float64 ``ref``."""
        y = torch.zeros(ref.size(0), 6, dtype=torch.float64, device=ref.device)
        bad = torch.zeros(ref.size(0), dtype=torch.bool, device=ref.device)
        zero = torch.zeros_like(ref[:, 0])
        for t in range(self.n_tables):
            n1, n2 = self.tab_n1[t], self.tab_n2[t]
            s1 = torch.where(finite, ref[:, self.tab_s1[t]], zero)
            s2 = torch.where(finite, ref[:, self.tab_s2[t]], zero)
            g1 = torch.clamp((s1 - self.tab_o1[t]) / self.tab_h1[t], 0.0, float(n1 - 1))
            g2 = torch.clamp((s2 - self.tab_o2[t]) / self.tab_h2[t], 0.0, float(n2 - 1))
            i1 = torch.clamp(torch.floor(g1), max=float(n1 - 2))
            i2 = torch.clamp(torch.floor(g2), max=float(n2 - 2))
            f1, f2 = g1 - i1, g2 - i2
            k = self.tab_offset[t] + i1.long() * n2 + i2.long()
            w00, w10, w01, w11 = (1.0 - f1) * (1.0 - f2), f1 * (1.0 - f2), (1.0 - f1) * f2, f1 * f2
            v, no = self.tab_values, self.tab_missing
            value = w00 * v[k] + w10 * v[k + n2] + w01 * v[k + 1] + w11 * v[k + n2 + 1]
            missing = w00 * no[k] + w10 * no[k + n2] + w01 * no[k + 1] + w11 * no[k + n2 + 1]
            y = y + value.unsqueeze(1) * self.eye[self.tab_axis[t]]
            bad = bad | (missing > 0.01)  # UNSUPPORTED_WEIGHT (a literal for TorchScript)
        return y, bad

    def _evaluate(self, ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(clamped u_comp (B, 6), unsupported (B,), finite (B,))`` of float64 ``ref``."""
        if ref.dim() != 2 or ref.size(1) != 24:  # N_REF (a literal for TorchScript)
            raise RuntimeError(
                "compensation expects reference signals of shape (B, 24), got "
                + str(list(ref.shape))
            )
        finite = torch.isfinite(ref).all(dim=1)
        r1 = torch.cat([ref, torch.ones_like(ref[:, :1])], dim=1)
        y = torch.mm(r1[:, self.factors].prod(dim=-1), self.mix)
        table, unsupported = self._tables(ref, finite)
        y = torch.maximum(torch.minimum(y + table, self.clamp), -self.clamp)
        return torch.where(finite.unsqueeze(1), y, torch.zeros_like(y)), unsupported, finite

    def values(self, ref: Tensor) -> Tensor:
        """Clamped ``u_comp`` (B, 6); a row with a non-finite signal gives 0."""
        if ref.dtype != torch.float64:
            ref = ref.to(torch.float64)
        return self._evaluate(ref)[0]

    def forward(self, ref: Tensor) -> tuple[Tensor, Tensor]:
        if ref.dtype != torch.float64:
            ref = ref.to(torch.float64)
        y, unsupported, finite = self._evaluate(ref)
        outside = ((ref < self.ref_low) | (ref > self.ref_high)) & self.used
        return y, outside.any(dim=1) | unsupported | ~finite
