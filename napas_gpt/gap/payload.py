r"""The payload's weight: the constant z force against the mass error seen on x and y.

A payload (a chuck, a wafer, a cable slab's share) is one mass :math:`\Delta m` on all three
translations. On x and y it shows as the generic mass error :math:`-\Delta m\,\ddot r`; on a
hovering stage the z reference does not accelerate, so on z it shows only through gravity,
as a constant force :math:`-\Delta m\,g` that the integrator holds. The two generic findings
are therefore one physical story, and they can be checked against each other:

.. math::
    F_{z,0} = -\Delta\bar m\, g + r,\qquad \Delta\bar m = \tfrac12(\Delta m_x + \Delta m_y)

The remainder :math:`r` [N] is what the payload does not explain: a z force offset (a cable,
the learned map's mean bias) or a z force-constant (gain) error :math:`\varepsilon = r /
(m g)` of the gravity compensation, which a hovering stage cannot tell apart (both are a
constant z force; see ``confusion_pairs``). So the check does not name an effect: it is a
generic finding that says how much of the z constant force the payload accounts for.

It is made only when x and y agree on the payload (same sign, within
:data:`MAX_XY_DISAGREEMENT` of each other): a mass error on one axis alone is an inertia or
a controller-scaling error, not a payload. ``r`` counts as zero within
:data:`WEIGHT_TOLERANCE` of the weight, or within three times the weight's spread from the
x-y disagreement, whichever is larger (the learned map's mean bias and the two mass
estimates both move the z constant force by a few % of the payload's weight).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = [
    "MAX_XY_DISAGREEMENT",
    "WEIGHT_TOLERANCE",
    "gain_error_reading",
    "payload_weight_finding",
]

#: Largest |dm_x - dm_y| / max(|dm_x|, |dm_y|) for which x and y see one payload.
MAX_XY_DISAGREEMENT = 0.25
#: Share of the payload's weight within which the z constant force counts as that weight.
WEIGHT_TOLERANCE = 0.1


def _find(findings: Sequence[dict[str, Any]], term: str, axis: str) -> dict[str, Any] | None:
    return next((f for f in findings if f.get("term") == term and f.get("axis") == axis), None)


def payload_weight_finding(
    findings: Sequence[dict[str, Any]], mass_z: float, gravity: float
) -> dict[str, Any] | None:
    """The payload check (module docstring) from the generic findings, or None when the
    findings hold no z constant force or no payload that x and y agree on.

    Args:
        findings: generic findings (``term``, ``axis``; ``delta_mass`` [kg] of
            ``mass_error``, ``value`` [N] of ``offset``).
        mass_z: the design mass on z [kg] (the gravity compensation is ``mass_z g``).
        gravity: [m/s^2].
    """
    mx, my, fz = (
        _find(findings, "mass_error", "x"),
        _find(findings, "mass_error", "y"),
        _find(findings, "offset", "z"),
    )
    if mx is None or my is None or fz is None:
        return None
    dm_x, dm_y, f0 = float(mx["delta_mass"]), float(my["delta_mass"]), float(fz["value"])
    top = max(abs(dm_x), abs(dm_y))
    if dm_x * dm_y <= 0 or abs(dm_x - dm_y) > MAX_XY_DISAGREEMENT * top:
        return None
    dm = 0.5 * (dm_x + dm_y)
    weight = -dm * gravity
    rest = f0 - weight
    tolerance = max(WEIGHT_TOLERANCE * abs(weight), 1.5 * abs(dm_x - dm_y) * gravity)
    relative = rest / (mass_z * gravity)
    head = (
        f"constant force on z {f0:+.3g} N against the weight of the payload that x and y "
        f"see ({dm:+.3g} kg: {weight:+.3g} N)"
    )
    if abs(rest) <= tolerance:
        text = f"{head}: it is that weight"
    else:
        text = (
            f"{head}: {rest:+.3g} N beyond it, a z force offset (a cable, the learned map's "
            f"mean) or a z force-constant error of {100 * relative:+.2g} % of m g; a hovering "
            "stage cannot tell these apart"
        )
    return {
        "term": "payload_weight",
        "axis": "z",
        "text": text,
        "payload_kg": dm,
        "weight_n": weight,
        "beyond_weight_n": rest,
        "explained_by_weight": abs(rest) <= tolerance,
        "gain_error_equivalent": relative,
        "tolerance_n": tolerance,
        "gravity_force_n": mass_z * gravity,
    }


def gain_error_reading(finding: dict[str, Any]) -> str:
    """What a ``payload_weight`` finding says of a z force-constant error, which the logs
    cannot tell from a z offset (the ``gain_error ~ static_map_per_log+offset`` pair): the
    size it would have, or the bound within which the payload's weight leaves it."""
    mg = float(finding["gravity_force_n"])
    if finding["explained_by_weight"]:
        bound = 100.0 * float(finding["tolerance_n"]) / mg
        return (
            "the z constant force is the payload's weight, so a z force-constant error is "
            f"within +-{bound:.2g} % of m g (unless a z offset cancels it)"
        )
    rest = float(finding["beyond_weight_n"])
    return (
        f"beyond the payload's weight the z constant force is {rest:+.3g} N: a z "
        f"force-constant error of {100.0 * rest / mg:+.2g} % of m g, or a z offset of that size"
    )
