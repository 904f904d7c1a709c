"""napas_gpt.gap: diagnose the sim-to-real gap of a closed-loop log.

Where it lies (axis, phase, band, space, regressor), which unmodelled effect causes it
(a candidate library fitted and ranked on held-out data under a significance rule), and
how far it shrinks once that effect is added (re-simulation)::

    from napas_gpt.data.log import load_log
    from napas_gpt.gap import diagnose, write_report

    report = diagnose(load_log("real.npz"), load_log("heldout.npz"))
    write_report(report, "out/")
    print(report.top_effect, report.shrink_pct)

Runs on a user's own logs: nothing in this package reads twin internals.
"""

from napas_gpt.gap.candidates import (
    ActuatorDelay,
    Basis,
    Candidate,
    EddyDamping,
    ForceCrosstalk,
    FrameCoupling,
    GainError,
    MagnetPitchRipple,
    SensorPeriodicError,
    Signals,
    TiltTrend,
    build_candidates,
    default_candidates,
)
from napas_gpt.gap.core import DEFAULTS, GapReport, diagnose, merged_config
from napas_gpt.gap.replay import SimModel, build_sim_model, compute_gap
from napas_gpt.gap.report import write_report

__all__ = [
    "DEFAULTS",
    "ActuatorDelay",
    "Basis",
    "Candidate",
    "EddyDamping",
    "ForceCrosstalk",
    "FrameCoupling",
    "GainError",
    "GapReport",
    "MagnetPitchRipple",
    "SensorPeriodicError",
    "Signals",
    "SimModel",
    "TiltTrend",
    "build_candidates",
    "build_sim_model",
    "compute_gap",
    "default_candidates",
    "diagnose",
    "merged_config",
    "write_report",
]
