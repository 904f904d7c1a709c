"""One batch of closed-loop runs (torch signals), built from a solved loop, and its conversion
to a log file."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from torch import Tensor

from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.data.signals import mask_to_runs
from napas_gpt.errors import NapasError

if TYPE_CHECKING:  # annotations only: the solver's types import nothing from here
    from napas_gpt.sim.problem import LoopProblem, LoopSolution

__all__ = ["SimResult", "loop_result"]


@dataclass
class SimResult:
    """One batch of closed-loop runs; signals are torch float64 (B, T, 6) unless noted.

    Attributes:
        t: (T,) numpy sample times [s].
        ref: reference pose r [m, rad].
        q: true translator pose.
        q_meas: measured pose ``q + n + g``.
        q_cm: estimated coil/metrology pose (what the machine logs) [m, rad].
        q_cm_true: true coil/metrology pose.
        f_fb: feedback wrench u_fb [N, N m].
        f_ff: feedforward wrench u_ff (gravity compensation included).
        f_dist: (B, T) true static z disturbance at the actual position [N].
        f_effects: summed dynamic-effect wrench.
        measurement_error: summed sensor-effect error g.
        constant_velocity: (T,) numpy bool mask of the constant-velocity phases.
        labels: one name per batch element (e.g. the feedforward).
        sample_rate: [Hz].
        info: method, passes, convergence, out-of-domain fraction of the GP inputs, ...
        meta: controller / feedforward / plant description for :meth:`to_log`.
    """

    t: NDArray[np.float64]
    ref: Tensor
    q: Tensor
    q_meas: Tensor
    q_cm: Tensor
    q_cm_true: Tensor
    f_fb: Tensor
    f_ff: Tensor
    f_dist: Tensor
    f_effects: Tensor
    measurement_error: Tensor
    constant_velocity: NDArray[np.bool_]
    labels: list[str]
    sample_rate: float
    info: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def error(self) -> Tensor:
        """Measured tracking error ``ref - q_meas`` (what the machine sees and logs)."""
        return self.ref - self.q_meas

    @property
    def true_error(self) -> Tensor:
        """True tracking error ``ref - q``."""
        return self.ref - self.q

    @property
    def batch(self) -> int:
        return int(self.q.shape[0])

    def to_log(self, meta: dict[str, Any] | None = None, index: int = 0) -> ClosedLoopLog:
        """Batch element ``index`` as a :class:`ClosedLoopLog` (``q`` = measured pose)."""
        if not 0 <= index < self.batch:
            raise NapasError(f"SimResult.to_log: index {index} outside the batch of {self.batch}")

        def arr(x: Tensor) -> NDArray[np.float64]:
            return x[index].detach().cpu().numpy().copy()

        full = {
            "sample_rate": self.sample_rate,
            "units": {
                "t": "s",
                "ref": "m, m, m, rad, rad, rad",
                "q": "m, m, m, rad, rad, rad",
                "q_cm": "m, m, m, rad, rad, rad",
                "f_fb": "N, N, N, N m, N m, N m",
                "f_ff": "N, N, N, N m, N m, N m",
            },
            "source": "napas_gpt closed-loop simulation",
            "label": self.labels[index],
            **{k: v for k, v in self.meta.items() if k != "feedforward"},
            "feedforward": self.meta.get("feedforward", [{}] * self.batch)[index],
            "constant_velocity": [list(run) for run in mask_to_runs(self.constant_velocity)],
            "simulation": {k: v for k, v in self.info.items() if _jsonable(v)},
        }
        full.update(meta or {})
        return ClosedLoopLog(
            t=self.t.copy(),
            ref=arr(self.ref),
            q=arr(self.q_meas),
            q_cm=arr(self.q_cm),
            f_fb=arr(self.f_fb),
            f_ff=arr(self.f_ff),
            meta=full,
            source=f"<simulation {self.labels[index]}>",
        )


def _jsonable(value: Any) -> bool:
    return isinstance(value, (int, float, str, bool, list, dict, type(None)))


def loop_result(
    problem: LoopProblem,
    solution: LoopSolution,
    *,
    t: np.ndarray,
    ref: Tensor,
    sensor_noise: Tensor | None,
    q_cm: Tensor,
    constant_velocity: np.ndarray,
    labels: list[str],
    sample_rate: float,
    info: dict[str, Any],
    meta: dict[str, Any],
) -> SimResult:
    """The solved loop as a :class:`SimResult`: the measured pose is ``q + n + g``, the
    position plus the interferometer noise ``n`` (none in a replay) and the sensor effects
    ``g``; ``q_cm`` is the logged coil/metrology pose estimate."""
    q_meas = solution.q if sensor_noise is None else solution.q + sensor_noise
    solved = ("q", "f_fb", "f_dist", "f_effects", "measurement_error")
    return SimResult(
        t=t,
        ref=ref,
        q_meas=q_meas + solution.measurement_error,
        q_cm=q_cm,
        constant_velocity=constant_velocity,
        q_cm_true=problem.q_cm_true,
        labels=labels,
        sample_rate=sample_rate,
        f_ff=problem.feedforward,
        info=info,
        meta=meta,
        **{name: getattr(solution, name) for name in solved},
    )
