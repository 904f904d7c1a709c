"""The sim stage's configuration: ``trajectory``, ``control`` and ``sim`` (one source).

These dataclasses hold every default; :func:`register_configs` stores them in Hydra's
ConfigStore as ``trajectory/base_paper``, ``control/base_default`` and ``sim/base_default``,
which the YAML files under ``conf/trajectory``, ``conf/control`` and ``conf/sim`` select.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from hydra.core.config_store import ConfigStore

from napas_gpt.constants import CONTROL_RATE_HZ, NAPAS_MASSES, VALIDATION_BANDWIDTH_HZ
from napas_gpt.sim.lifted import DEFAULT_BLOCK_LENGTH
from napas_gpt.sim.solver import LoopOptions
from napas_gpt.sim.twin_plant import DEFAULT_ROTATION_NOISE

__all__ = ["ControlConfig", "SimConfig", "TrajectoryConfig", "register_configs"]


@dataclass
class TrajectoryConfig:
    """The validation trajectory (``trajectory/base_paper``), SI units.

    ``waypoints`` None means :func:`paper_validation_waypoints`.
    """

    vmax: float = 0.002
    amax: float = 0.02
    jmax: float = 0.5
    dmax: float = 20.0
    dwell: float = 1.0
    lead_in: float = 0.5
    lead_out: float = 1.0
    z_reference: float = 0.0
    waypoints: list[list[float]] | None = None


@dataclass
class ControlConfig:
    """Feedback design (``control/base_default``): the paper's low-bandwidth loop."""

    bandwidth_hz: float = VALIDATION_BANDWIDTH_HZ
    fs: float = CONTROL_RATE_HZ
    integrator_ratio: float = 5.0
    lead_ratio: float = 3.0
    lowpass_ratio: float = 8.0
    lowpass_damping: float = 0.7
    masses: list[float] = field(default_factory=lambda: list(NAPAS_MASSES))


@dataclass
class SimConfig:
    """Simulation settings (``sim/base_default``)."""

    method: str = "fixed_point"
    tol: float = 1e-12
    max_iter: int = 50
    block_length: int = DEFAULT_BLOCK_LENGTH
    noise: bool = True
    rotation_noise: float = DEFAULT_ROTATION_NOISE
    initial_state: str = "equilibrium"
    speed_sweep: list[float] = field(default_factory=list)
    #: torch intra-op threads during the run (0: leave torch's setting). The loop's ops are
    #: small; on a shared 2-core machine extra threads mostly add contention.
    threads: int = 1

    def loop_options(self) -> LoopOptions:
        """The solver settings of :func:`~napas_gpt.sim.loop.simulate` these settings set."""
        return LoopOptions(**{f.name: getattr(self, f.name) for f in fields(LoopOptions)})


def register_configs(cs: ConfigStore) -> None:
    """Store ``trajectory/base_paper``, ``control/base_default``, ``sim/base_default``."""
    cs.store(group="trajectory", name="base_paper", node=TrajectoryConfig)
    cs.store(group="control", name="base_default", node=ControlConfig)
    cs.store(group="sim", name="base_default", node=SimConfig)
