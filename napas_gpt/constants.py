"""NAPAS constants: the one definition of the stage's mass, inertias, gravity and rates.

The twin, the controller design, the simulator and the gap's nominal model all start from
these; configs that override them (``twin.mass``, ``control.masses``, ``gap.sim.masses``)
are user choices, not second definitions.
"""

from __future__ import annotations

__all__ = [
    "AXIS_NAMES",
    "CONTROL_RATE_HZ",
    "GRAVITY",
    "NAPAS_INERTIAS",
    "NAPAS_MASS",
    "NAPAS_MASSES",
    "PAPER_FLOWN_BFR",
    "PAPER_TABLE1_BFR",
    "PAPER_VALIDATION",
    "VALIDATION_BANDWIDTH_HZ",
]

#: Rigid-body axes after commutation and decoupling, in the order of every 6-vector.
AXIS_NAMES: tuple[str, ...] = ("x", "y", "z", "rx", "ry", "rz")
#: Translator mass [kg] (the paper's 0.46 N repeatability is ~0.5 % of m g at 9.4 kg).
NAPAS_MASS = 9.4
#: Translator inertias (Jx, Jy, Jz) [kg m^2].
NAPAS_INERTIAS: tuple[float, float, float] = (0.07, 0.07, 0.14)
#: Per-axis masses / inertias in :data:`AXIS_NAMES` order [kg, kg m^2].
NAPAS_MASSES: tuple[float, ...] = (NAPAS_MASS,) * 3 + NAPAS_INERTIAS
#: Gravitational acceleration [m/s^2], z up.
GRAVITY = 9.81
#: Sample rate of the controller, the trajectories and the logs [Hz].
CONTROL_RATE_HZ = 2000.0
#: Crossover of the paper's low-bandwidth validation controller [Hz].
VALIDATION_BANDWIDTH_HZ = 9.5

#: Paper Table 1: held-out BFR [%] per kernel on the machine's grid.
PAPER_TABLE1_BFR: dict[str, float] = {
    "rbf": 77.62,
    "linear_rbf": 77.60,
    "linear_rbf_periodic": 85.77,
}
#: Paper Section 4: held-out BFR [%] of the predictor flown on the machine (Linear + RBF, SR on
#: the best of 1000 random 200-point subsets).
PAPER_FLOWN_BFR = 65.37
#: Paper Tables 2-3, under the validation ``metrics.json`` keys: the uncompensated z error
#: [m] (whole trajectory, and l2 at constant velocity) and the GP feedforward's reductions [%].
PAPER_VALIDATION: dict[str, float] = {
    "l2_none": 6.4e-6,
    "linf_none": 21.9e-6,
    "l2cv_none": 10.2e-6,
    "reduction_l2_pct": 47.03,
    "reduction_linf_pct": 54.47,
    "reduction_l2cv_pct": 57.06,
}
