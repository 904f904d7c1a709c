"""napas_gpt.gap: diagnose the sim-to-real gap of a closed-loop log.

Where it lies (axis, phase, band, space, regressor), which unmodelled effect causes it
(a candidate library fitted and ranked on held-out data under a significance rule), and
how far it shrinks once that effect is added (re-simulation with the project's
closed-loop engine, :mod:`napas_gpt.sim`)::

    from napas_gpt.data.log import load_log
    from napas_gpt.gap import diagnose, write_report

    report = diagnose(load_log("real.npz"), load_log("heldout.npz"))
    write_report(report, "out/")
    print(report.top_effect, report.shrink_pct)

Modules, in the order the diagnosis uses them: :mod:`~napas_gpt.gap.config` (the
structured ``gap`` config), :mod:`~napas_gpt.gap.signals` (what is read from a log),
:mod:`~napas_gpt.gap.terms` (candidate interface, fitted terms as simulator plug-ins),
:mod:`~napas_gpt.gap.static_candidates` / :mod:`~napas_gpt.gap.loop_candidates` /
:mod:`~napas_gpt.gap.candidates` (the library), :mod:`~napas_gpt.gap.sim_model` (nominal
model and re-simulation), :mod:`~napas_gpt.gap.equivalent_force` (the gap),
:mod:`~napas_gpt.gap.noise`, :mod:`~napas_gpt.gap.fit`, :mod:`~napas_gpt.gap.selection`
(attribution), :mod:`~napas_gpt.gap.localize`, :mod:`~napas_gpt.gap.core` (the stages of
:func:`diagnose`) and :mod:`~napas_gpt.gap.report`.

Runs on a user's own logs: nothing in this package reads twin internals.
"""

from napas_gpt.gap.candidates import (
    ActuatorDelay,
    EddyDamping,
    ForceCrosstalk,
    FrameCoupling,
    GainError,
    MagnetPitchRipple,
    SensorPeriodicError,
    TiltTrend,
    build_candidates,
    default_candidates,
)
from napas_gpt.gap.config import GapConfig, gap_config, merged_config, register_configs
from napas_gpt.gap.core import GapReport, diagnose
from napas_gpt.gap.equivalent_force import compute_gap
from napas_gpt.gap.report import write_report
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.sim_model import SimModel, build_sim_model, resimulate
from napas_gpt.gap.terms import Basis, Candidate, FittedCandidate, LoopSignals

__all__ = [
    "ActuatorDelay",
    "Basis",
    "Candidate",
    "EddyDamping",
    "FittedCandidate",
    "ForceCrosstalk",
    "FrameCoupling",
    "GainError",
    "GapConfig",
    "GapReport",
    "LoopSignals",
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
    "gap_config",
    "merged_config",
    "register_configs",
    "resimulate",
    "write_report",
]
