r"""From a diagnosis to the compensation feedforward: the fitted effects as reference terms.

The diagnosis fits each candidate as a force *the real stage has and the sim lacks*,
``F = theta . basis`` (:mod:`napas_gpt.gap.loop_candidates`); this module reads the
fitted parameters back as physical ones and hands them to the builders of
:mod:`napas_gpt.sim.compensation` (the wrench ``u_comp = -F`` along the reference):

=====================  ==========================================  ===========================
candidate              fitted parameter (basis column)             physical parameter
=====================  ==========================================  ===========================
``eddy_damping``       ``damping_a`` (column ``-v_a``)             ``c_a`` [N s/m], F = -c v
                       ``cubic_a`` (column ``-s^2 v_a``)           ``c_3a`` [N s^3/m^3]
                       ``lift_z`` (column ``v_x^2 + v_y^2``)       ``c_L`` [N s^2/m^2]
``force_crosstalk``    ``t_from_s`` (column ``F_s,cmd``)           ``k_ts`` [-]
``actuator_delay``     ``delay`` (nonlinear; offset gain 1)        ``tau`` [s]
``gain_error``         ``gain_error_a`` (column ``F_a,cmd``)       ``eps_a`` [-]
=====================  ==========================================  ===========================

Effects the diagnosis accepts but a reference feedforward cannot correct go to the spec's
``not_compensable`` list with the reason: sensor errors (the loop tracks the measurement),
static z forces of the pose (a function of ``w``: the GP feedforward's job; retrain it on
data with the effect) and generic nuisance terms (no physical model). The reference box
is taken from the diagnosed log's reference (its central-difference derivatives,
:func:`~napas_gpt.gap.signals.signals_from_log`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import CompensationSpec, CompensationTable, CompensationTerm
from napas_gpt.gap.candidates import BUILTIN
from napas_gpt.gap.core import GapReport
from napas_gpt.gap.loop_candidates import ActuatorDelay, EddyDamping, ForceCrosstalk, GainError
from napas_gpt.gap.signals import signals_from_log
from napas_gpt.gap.static_candidates import FrameCoupling, MagnetPitchRipple, TiltTrend
from napas_gpt.gap.terms import GENERIC_KIND
from napas_gpt.gap.verdict import IDENTIFIED_T
from napas_gpt.sim.compensation import (
    SENSOR_REASON,
    compensation_spec,
    crosstalk_terms,
    delay_terms,
    eddy_terms,
    gain_terms,
)

__all__ = [
    "STATIC_REASON",
    "compensation_from_report",
    "effect_compensation",
    "log_reference_signals",
    "report_masses",
]

STATIC_REASON = (
    "a z force of the pose w, not of the reference signals: the GP feedforward's job"
    " (retrain it on data that contains the effect)"
)
GENERIC_REASON = "a generic nuisance term (no physical model to compensate)"
_STATIC = {c.name for c in (MagnetPitchRipple, FrameCoupling, TiltTrend)}


def log_reference_signals(log: ClosedLoopLog) -> np.ndarray:
    """The log's 24 reference signals (T, 24): pose and its central differences."""
    sig = signals_from_log(log, [1.0] * len(AXIS_NAMES), pose_lowpass_hz=None)
    return np.concatenate([sig.ref, sig.ref_vel, sig.ref_acc, sig.ref_jerk], axis=1)


def _prefixed(params: Mapping[str, float], prefix: str) -> dict[str, float]:
    """``{axis: value}`` of the parameters named ``<prefix><axis>``."""
    return {k[len(prefix) :]: float(v) for k, v in params.items() if k.startswith(prefix)}


def effect_compensation(
    kind: str,
    params: Mapping[str, float],
    masses: Sequence[float],
    *,
    name: str | None = None,
    delay_axes: Sequence[str] = AXIS_NAMES,
) -> tuple[list[CompensationTerm], str | None]:
    """``(terms, reason)`` of one fitted effect of built-in ``kind`` (module table):
    the compensation terms, or no terms and why it is not compensable."""
    name = name or kind
    if kind == EddyDamping.name:
        lift = float(params.get("lift_z", 0.0))
        cubic = _prefixed(params, "cubic_")
        return eddy_terms(_prefixed(params, "damping_"), lift, name, cubic), None
    if kind == ForceCrosstalk.name:
        gains = {}
        for key, value in params.items():
            target, sep, source = key.partition("_from_")
            if sep and target in AXIS_NAMES and source in AXIS_NAMES:
                gains[(target, source)] = float(value)
        return crosstalk_terms(gains, masses, name), None
    if kind == ActuatorDelay.name:
        if "delay" not in params:
            raise NapasError(f"compensation of {name}: the fitted parameters lack 'delay'")
        return delay_terms(float(params["delay"]), delay_axes, masses, name), None
    if kind == GainError.name:
        return gain_terms(_prefixed(params, "gain_error_"), masses, effect=name), None
    if kind in BUILTIN and BUILTIN[kind].kind == "sensor":
        return [], SENSOR_REASON
    if kind in _STATIC:
        return [], STATIC_REASON
    if kind == GENERIC_KIND:
        return [], GENERIC_REASON
    return [], f"no compensation model for candidate {kind!r}"


def _spec(
    effects: list[tuple[str, str, Mapping[str, float], Sequence[str]]],
    masses: Sequence[float],
    reference_signals: Any,
    metadata: Mapping[str, Any],
    tables: Sequence[CompensationTable] = (),
) -> CompensationSpec:
    terms: list[CompensationTerm] = []
    left: list[dict[str, str]] = []
    for kind, name, params, delay_axes in effects:
        new, reason = effect_compensation(kind, params, masses, name=name, delay_axes=delay_axes)
        terms += new
        if reason is not None:
            left.append({"effect": name, "reason": reason})
    meta = {"masses": [float(m) for m in masses], **dict(metadata)}
    return compensation_spec(
        terms, reference_signals, not_compensable=left, metadata=meta, tables=tables
    )


def identified_parameters(
    params: Mapping[str, float], stds: Mapping[str, float]
) -> dict[str, float]:
    """``params`` with every value below :data:`~napas_gpt.gap.verdict.IDENTIFIED_T`
    standard errors set to 0: a value the logs do not identify (the report marks it so) is
    compensated as 0, not with a sign the data cannot tell. A parameter without a standard
    error, such as a searched delay, is kept."""
    out = {}
    for key, value in params.items():
        std = stds.get(key)
        keep = std is None or (math.isfinite(float(std)) and abs(value) >= IDENTIFIED_T * std)
        out[key] = float(value) if keep else 0.0
    return out


def report_masses(report: GapReport) -> list[float]:
    """The report's sim controller masses (the feedforward's) [kg, kg m^2]."""
    try:
        return [float(m) for m in report.details["sim"]["controller"]["masses"]]
    except (KeyError, TypeError):
        raise NapasError(
            "compensation_from_report: the report has no sim controller masses"
        ) from None


def compensation_from_report(
    report: GapReport,
    reference_signals: Any,
    *,
    masses: Sequence[float] | None = None,
    tables: Sequence[CompensationTable] = (),
) -> CompensationSpec:
    """The compensation of a :func:`~napas_gpt.gap.core.diagnose` report's named effects
    (selected and partial, with their fitted parameters; a selected effect's parameters
    that the logs do not identify, :func:`identified_parameters`, are compensated as 0),
    plus ``tables`` (e.g. :func:`~napas_gpt.gap.map_correction.fit_map_correction`).

    ``masses`` default to :func:`report_masses`; the report does not record an actuator
    delay's axes, so it is applied on all axes (the candidate's default).
    """
    details = report.details
    if masses is None:
        masses = report_masses(report)
    stds = details.get("selected_params_std", {})
    named = [
        (name, identified_parameters(params, stds.get(name, {})))
        for name, params in details.get("selected_params", {}).items()
    ]
    named += [(p["effect"], p["params"]) for p in details.get("partial", [])]
    effects = [(name, name, params, AXIS_NAMES) for name, params in named]
    meta = {"source": "gap diagnosis report", "top_effect": report.top_effect}
    return _spec(effects, masses, reference_signals, meta, tables)
