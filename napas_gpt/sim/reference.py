"""A sampled 6-DOF reference for the closed loop (SI units), from an x-y path or a standstill."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError
from napas_gpt.sim.trajectory import DEFAULT_STAGE_RANGE, Phase, Trajectory

#: |z reference| above this [m] is a unit error (mm or um read as m): a maglev translator
#: levitates within millimetres of its nominal airgap.
MAX_Z_REFERENCE_M = 0.01

__all__ = ["Reference", "as_reference"]

N_AXES = len(AXIS_NAMES)


@dataclass(frozen=True)
class Reference:
    """A sampled 6-DOF reference, ``pos``/``vel``/``acc`` (T x 6) or (B x T x 6), SI units.

    Attributes:
        t: (T,) sample times [s], uniform at ``ts``.
        pos, vel, acc: reference pose and its derivatives, axis order x, y, z, rx, ry, rz.
        ts: sampling time [s].
        constant_velocity: (T,) bool, constant-velocity phase of the x-y moves.
        phase: (T,) int8 :class:`~napas_gpt.sim.trajectory.Phase` code.
        jerk: the third derivative, like ``acc``; None: the central difference of ``acc``
            (:meth:`signals`).
    """

    t: NDArray[np.float64]
    pos: NDArray[np.float64]
    vel: NDArray[np.float64]
    acc: NDArray[np.float64]
    ts: float
    constant_velocity: NDArray[np.bool_]
    phase: NDArray[np.int8]
    jerk: NDArray[np.float64] | None = None

    @classmethod
    def from_trajectory(
        cls,
        trajectory: Trajectory,
        z: float = 0.0,
        rotations: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> Reference:
        """x, y from an :func:`~napas_gpt.sim.trajectory.xy_path`; z and rotations constant."""
        n = len(trajectory)
        pos = np.zeros((n, N_AXES))
        vel = np.zeros((n, N_AXES))
        acc = np.zeros((n, N_AXES))
        jerk = np.zeros((n, N_AXES))
        pos[:, :2], vel[:, :2], acc[:, :2] = trajectory.pos, trajectory.vel, trajectory.acc
        jerk[:, :2] = trajectory.jerk
        pos[:, 2] = float(z)
        pos[:, 3:] = np.asarray(rotations, dtype=np.float64)
        return cls(
            t=trajectory.t.copy(),
            pos=pos,
            vel=vel,
            acc=acc,
            ts=float(trajectory.ts),
            constant_velocity=trajectory.constant_velocity.copy(),
            phase=trajectory.phase.copy(),
            jerk=jerk,
        )

    @classmethod
    def constant(cls, position: Any, duration: float, ts: float) -> Reference:
        """Standstill at ``position`` (6,) or (B x 6) for ``duration`` seconds."""
        position = np.asarray(position, dtype=np.float64)
        n = int(round(float(duration) / float(ts))) + 1
        if position.ndim == 1:
            pos = np.broadcast_to(position, (n, position.shape[0])).copy()
        else:
            pos = np.broadcast_to(position[:, None, :], (position.shape[0], n, position.shape[1]))
            pos = pos.copy()
        return cls(
            t=np.arange(n) * float(ts),
            pos=pos,
            vel=np.zeros_like(pos),
            acc=np.zeros_like(pos),
            ts=float(ts),
            constant_velocity=np.zeros(n, dtype=bool),
            phase=np.full(n, int(Phase.STANDSTILL), dtype=np.int8),
            jerk=np.zeros_like(pos),
        )

    def signals(self) -> NDArray[np.float64]:
        """The 24 reference signals ``[pos, vel, acc, jerk]`` (..., T, 24) in the order of
        :data:`~napas_gpt.export.compensation.REF_SIGNALS` (the compensation's input)."""
        jerk = self.jerk if self.jerk is not None else np.gradient(self.acc, self.ts, axis=-2)
        parts = np.broadcast_arrays(self.pos, self.vel, self.acc, jerk)
        return np.concatenate(parts, axis=-1)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def validate(
        self,
        where: str,
        stage_range: tuple[tuple[float, float], tuple[float, float]] = DEFAULT_STAGE_RANGE,
    ) -> None:
        """Shapes, finiteness, uniform sampling and the x-y stage range."""
        n = len(self)
        if n < 2:
            raise NapasError(f"{where}: reference needs >= 2 samples, got {n}")
        if not (math.isfinite(self.ts) and self.ts > 0.0):
            raise NapasError(f"{where}: reference ts must be > 0 s, got {self.ts}")
        for name in ("pos", "vel", "acc", "jerk"):
            a = getattr(self, name)
            if a is None:
                continue
            if a.ndim not in (2, 3) or a.shape[-2:] != (n, N_AXES):
                raise NapasError(
                    f"{where}: reference {name} must be (T x 6) or (B x T x 6) with T={n}, "
                    f"got {a.shape}"
                )
            if not np.all(np.isfinite(a)):
                raise NapasError(f"{where}: reference {name} has non-finite values")
        if np.any(np.abs(np.diff(self.t) - self.ts) > 1e-9 * max(self.ts, 1.0)):
            raise NapasError(f"{where}: reference t is not uniformly sampled at ts={self.ts:g} s")
        z_top = float(np.max(np.abs(self.pos[..., 2])))
        if z_top > MAX_Z_REFERENCE_M:
            raise NapasError(
                f"{where}: reference z reaches {z_top:g} m (trajectory.z_reference is the "
                f"levitation offset from the nominal airgap, in m: at most {MAX_Z_REFERENCE_M:g})"
            )
        (xmin, xmax), (ymin, ymax) = stage_range
        x, y = self.pos[..., 0], self.pos[..., 1]
        if x.min() < xmin or x.max() > xmax or y.min() < ymin or y.max() > ymax:
            raise NapasError(
                f"{where}: reference leaves the stage range x in [{xmin:g}, {xmax:g}], "
                f"y in [{ymin:g}, {ymax:g}] m (x in [{x.min():g}, {x.max():g}], "
                f"y in [{y.min():g}, {y.max():g}] m)"
            )


def as_reference(reference: Trajectory | Reference, z: float, where: str) -> Reference:
    if isinstance(reference, Trajectory):
        return Reference.from_trajectory(reference, z=z)
    if isinstance(reference, Reference):
        return reference
    raise NapasError(
        f"{where}: reference must be a Trajectory or Reference, got {type(reference).__name__}"
    )
