r"""Compensation terms of the loop effects, and the oracle compensation of a twin plant.

Each builder turns the physical parameters of one effect into
:class:`~napas_gpt.export.compensation.CompensationTerm` s: the wrench to *add* to the
feedforward so that, along the reference, it cancels the effect's force (``u_comp = -F``
to first order). ``m`` are the feedforward's (controller design) masses per axis [kg,
kg m^2], ``r`` the reference:

* force crosstalk ``F_t = k_s F_s,cmd``: the known part of the command is the rigid-body
  feedforward ``m_s a_s,ref``, so ``u_t = -k_s m_s a_s,ref`` (the feedback part of
  ``F_s,cmd`` is not known ahead and stays);
* eddy damping ``F_a = -c_a v_a``, lift ``F_z = c_L (v_x^2 + v_y^2)``: ``u_a = +c_a
  v_a,ref``, ``u_z = -c_L (v_x,ref^2 + v_y,ref^2)``;
* actuator delay ``F_appl(t) = F_cmd(t - tau)``: advance the feedforward, ``F_ff(t + tau)
  ~ F_ff + tau dF_ff/dt``, so ``u_a = +m_a tau jerk_a,ref`` (first order in ``tau``; the
  GP part changes slowly and is not advanced);
* gain error ``F_appl = (1 + eps) F_cmd``: divide the feedforward by ``1 + eps``, i.e.
  ``u_a = -eps / (1 + eps) m_a a_a,ref`` and, on z, the constant ``-eps / (1 + eps) m_z g``
  (the GP's z force is also scaled by ``1 + eps``: a second-order remainder).

Sensor errors have no feedforward compensation: the loop follows the measured position,
so a force cannot remove an error in the measurement (:data:`SENSOR_REASON`).

:func:`compensation_spec` records the reference box and the clamp;
:func:`oracle_compensation` builds the spec from a plant's true effects (the twin's loop
effects, :mod:`napas_gpt.twin.loop_effects`): the "knows every effect" reference.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from napas_gpt.constants import AXIS_NAMES, GRAVITY
from napas_gpt.data.statistics import CLAMP_FACTOR
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import (
    CompensationSpec,
    CompensationTable,
    CompensationTerm,
    reference_compensation,
    signal_box,
)
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.twin import loop_effects

__all__ = [
    "SENSOR_REASON",
    "compensation_spec",
    "crosstalk_terms",
    "delay_terms",
    "eddy_terms",
    "gain_terms",
    "oracle_compensation",
]

SENSOR_REASON = (
    "a measurement error, not a force: the loop tracks the measured position, so no"
    " feedforward force can remove it (correct the sensor, e.g. a calibration table)"
)
"""Why a sensor effect is listed as not compensable."""
CLAMP_FLOOR = 1e-3
"""Smallest clamp per axis [N, N m] (axes without terms)."""
BOX_MARGIN = 0.05
"""The reference box is widened by this fraction of its width on each side: a log's
derivatives are central differences, which undershoot the exact peaks slightly."""


def crosstalk_terms(
    gains: Mapping[tuple[str, str], float], masses: Sequence[float], effect: str = "force_crosstalk"
) -> list[CompensationTerm]:
    """``F_t = k_ts F_s,cmd`` for ``gains[(target, source)] = k_ts``: ``u_t = -k_ts m_s a_s``."""
    out = []
    for (target, source), k in gains.items():
        m = float(masses[AXIS_NAMES.index(source)])
        out.append(
            CompensationTerm(
                target, -k * m, {f"acc_{source}": 1}, effect, f"-k_{target}{source} m_{source}"
            )
        )
    return out


def eddy_terms(
    damping: Mapping[str, float],
    lift: float,
    effect: str = "eddy_damping",
    cubic: Mapping[str, float] | None = None,
) -> list[CompensationTerm]:
    """``F_a = -(c_a + c_3a |v_xy|^2) v_a`` (``damping[a] = c_a``, ``cubic[a] = c_3a``) and
    ``F_z = c_L |v_xy|^2`` (``lift``)."""
    out = [
        CompensationTerm(a, float(c), {f"vel_{a}": 1}, effect, f"c_{a}") for a, c in damping.items()
    ]
    for a, c in (cubic or {}).items():
        for b in ("x", "y") if c != 0.0 else ():
            monomial = {f"vel_{b}": 2}
            monomial[f"vel_{a}"] = monomial.get(f"vel_{a}", 0) + 1
            out.append(CompensationTerm(a, float(c), monomial, effect, f"c3_{a}"))
    if lift != 0.0:
        out += [
            CompensationTerm("z", -float(lift), {f"vel_{a}": 2}, effect, "-c_L") for a in ("x", "y")
        ]
    return out


def delay_terms(
    delay: float, axes: Sequence[str], masses: Sequence[float], effect: str = "actuator_delay"
) -> list[CompensationTerm]:
    """``F_appl(t) = F_cmd(t - tau)``: ``u_a = m_a tau jerk_a`` (first-order advance)."""
    return [
        CompensationTerm(
            a, float(masses[AXIS_NAMES.index(a)]) * float(delay), {f"jerk_{a}": 1}, effect, "m tau"
        )
        for a in axes
    ]


def gain_terms(
    errors: Mapping[str, float],
    masses: Sequence[float],
    gravity: float = GRAVITY,
    effect: str = "gain_error",
) -> list[CompensationTerm]:
    """``F_appl,a = (1 + eps_a) F_cmd,a``: ``u_a = -eps_a / (1 + eps_a) (m_a a_a [+ m_z g])``."""
    out = []
    for a, eps in errors.items():
        if eps <= -1.0:
            raise NapasError(f"gain_terms: gain error on {a} must be > -1, got {eps}")
        factor = -float(eps) / (1.0 + float(eps))
        m = float(masses[AXIS_NAMES.index(a)])
        out.append(CompensationTerm(a, factor * m, {f"acc_{a}": 1}, effect, "-eps/(1+eps) m"))
        if a == "z":
            out.append(CompensationTerm(a, factor * m * gravity, {}, effect, "-eps/(1+eps) m g"))
    return out


def compensation_spec(
    terms: Sequence[CompensationTerm],
    reference_signals: Any,
    *,
    not_compensable: Sequence[Mapping[str, str]] = (),
    metadata: Mapping[str, Any] | None = None,
    clamp_factor: float = CLAMP_FACTOR,
    margin: float = BOX_MARGIN,
    tables: Sequence[CompensationTable] = (),
) -> CompensationSpec:
    """The spec of ``terms`` and ``tables`` with the box of ``reference_signals`` (N, 24)
    (widened by ``margin`` of its width) and a clamp of ``clamp_factor`` times the largest
    ``|u_comp|`` along them per axis (at least :data:`CLAMP_FLOOR`), as the GP's clamp is a
    multiple of its training range."""
    ref = np.asarray(reference_signals, dtype=np.float64).reshape(-1, 24)
    low, high = signal_box(ref)
    low, high = low - margin * (high - low), high + margin * (high - low)
    wide = CompensationSpec(
        list(terms), low, high, np.full(len(AXIS_NAMES), 1e300), tables=list(tables)
    )
    u, _ = reference_compensation(wide, ref)
    peak = np.abs(u.numpy()).max(axis=0)
    clamp = np.maximum(float(clamp_factor) * peak, CLAMP_FLOOR)
    return CompensationSpec(
        list(terms),
        low,
        high,
        clamp,
        [dict(e) for e in not_compensable],
        dict(metadata or {}),
        list(tables),
    )


def _effect_terms(effect: Any, masses: Sequence[float], gravity: float) -> list[CompensationTerm]:
    """The compensation terms of one of the twin's dynamic effects (``scale`` included)."""
    s = float(effect.scale)
    if isinstance(effect, loop_effects.ForceCrosstalk):
        gains = {("z", "x"): s * float(effect.x_to_z), ("z", "y"): s * float(effect.y_to_z)}
        return crosstalk_terms(gains, masses, effect.name)
    if isinstance(effect, loop_effects.EddyDamping):
        drag = s * float(effect.drag)
        damping = {"z": s * float(effect.damping)}
        if effect.in_plane_drag:
            damping = {"x": drag, "y": drag, **damping}
        return eddy_terms(damping, drag / float(effect.characteristic_speed), effect.name)
    if isinstance(effect, loop_effects.ActuatorDelay):
        return delay_terms(s * float(effect.delay), effect.axes, masses, effect.name)
    if isinstance(effect, loop_effects.GainError):
        return gain_terms({a: s * float(effect.error) for a in effect.axes}, masses, gravity)
    raise NapasError(f"oracle_compensation: no compensation model for effect {effect.name!r}")


def oracle_compensation(
    plant: RigidBodyPlant, masses: Sequence[float], reference_signals: Any
) -> CompensationSpec:
    """The compensation of every enabled loop effect of ``plant`` from its true parameters.

    ``masses``: the feedforward's design masses; ``reference_signals`` (N, 24): the
    reference the box and clamp are taken from (:func:`compensation_spec`).
    """
    terms: list[CompensationTerm] = []
    for effect in plant.dynamic_effects:
        if effect.enabled and effect.scale != 0.0:
            terms += _effect_terms(effect, masses, plant.gravity)
    left = [
        {"effect": e.name, "reason": SENSOR_REASON}
        for e in plant.sensor_effects
        if e.enabled and e.scale != 0.0
    ]
    return compensation_spec(
        terms,
        reference_signals,
        not_compensable=left,
        metadata={"source": "oracle (the plant's true effect parameters)", "masses": list(masses)},
    )
