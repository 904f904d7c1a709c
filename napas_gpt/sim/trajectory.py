"""x-y move sequences: the reference trajectories the validation and the gap logs fly.

Multi-move x-y paths (:func:`xy_path`) run every straight or diagonal move as one
fourth-order (snap-limited) profile (:mod:`napas_gpt.sim.profile`) along the move
direction, so both axes start and stop together; each sample carries its motion
:class:`Phase`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.errors import NapasError, nonnegative_number, positive_number
from napas_gpt.sim.profile import (
    CONSTANT_VELOCITY_SEGMENT,
    FourthOrderProfile,
    fourth_order_profile,
    round_up_to_samples,
)

__all__ = [
    "DEFAULT_STAGE_RANGE",
    "PathSegment",
    "Phase",
    "Setpoint",
    "Trajectory",
    "paper_validation_waypoints",
    "xy_path",
]

#: Default admissible x and y range of the NAPAS translator, ``((xmin, xmax), (ymin, ymax))`` [m].
DEFAULT_STAGE_RANGE: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.11), (0.0, 0.11))


class Phase(IntEnum):
    """Motion phase label of each trajectory sample (stored as ``int8``).

    ``STANDSTILL`` (0): at rest (dwell, before the first and after the last move).
    ``ACCELERATING`` (1): inside a move but outside its constant-velocity phase, i.e.
    any segment with nonzero acceleration or jerk, including deceleration.
    ``CONSTANT_VELOCITY`` (2): the ``t4`` phase of a move. Settling is not a reference
    property; the gap diagnosis derives it from the standstill samples after a move.
    """

    STANDSTILL = 0
    ACCELERATING = 1
    CONSTANT_VELOCITY = 2


@dataclass(frozen=True)
class Setpoint:
    """x-y reference at a set of times: ``t`` (N,) and ``pos``..``snap`` (N x 2), SI units."""

    t: FloatArray
    pos: FloatArray
    vel: FloatArray
    acc: FloatArray
    jerk: FloatArray
    snap: FloatArray


@dataclass(frozen=True)
class PathSegment:
    """One straight (or diagonal) move of an x-y path.

    The move is the 1-D ``profile`` along the path coordinate ``s`` (``0 .. length``),
    mapped onto the plane as ``pos = start + direction * s``.

    Attributes:
        index: move number in the path (0-based).
        start, end: end points (2,) [m].
        direction: unit vector from start to end (zeros for a zero-length move).
        length: Euclidean distance [m].
        profile: the path-coordinate profile.
        start_time: time of the move start within the trajectory [s].
        start_sample: sample index of the move start within the trajectory.
    """

    index: int
    start: FloatArray
    end: FloatArray
    direction: FloatArray
    length: float
    profile: FourthOrderProfile
    start_time: float
    start_sample: int

    @property
    def duration(self) -> float:
        """Move duration [s]."""
        return self.profile.total_time

    def evaluate(self, t: ArrayLike) -> Setpoint:
        """Exact x-y setpoint at trajectory times ``t`` [s] (rests outside the move)."""
        times = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s, ds, dds, ddds, dddds = self.profile.evaluate(times - self.start_time)
        return self._to_plane(times, s, ds, dds, ddds, dddds)

    def _to_plane(self, times: FloatArray, *path: FloatArray) -> Setpoint:
        s, ds, dds, ddds, dddds = path
        u = self.direction
        pos = self.start[None, :] + s[:, None] * u[None, :]
        # At the end of the move, use the waypoint itself: start + u*length may differ
        # from it in the last bit.
        at_end = s == self.length
        pos[at_end] = self.end
        return Setpoint(
            t=times,
            pos=pos,
            vel=ds[:, None] * u[None, :],
            acc=dds[:, None] * u[None, :],
            jerk=ddds[:, None] * u[None, :],
            snap=dddds[:, None] * u[None, :],
        )


@dataclass(frozen=True)
class Trajectory(Setpoint):
    """A sampled x-y reference, all arrays float64 at ``t_k = k ts`` unless noted.

    Attributes:
        t: (T,) sample times [s].
        pos, vel, acc, jerk, snap: (T x 2) x and y reference and derivatives.
        segment: (T,) int index of the move a sample belongs to, -1 at standstill
            (dwell, lead-in, lead-out and the final rest sample).
        constant_velocity: (T,) bool, True in the constant-velocity phase of a move.
        phase: (T,) int8 :class:`Phase` code (0 standstill, 1 accelerating or
            decelerating, 2 constant velocity).
        ts: sampling time [s].
        waypoints: (K x 2) move end points [m].
        segments: the moves, in order.
    """

    segment: NDArray[np.int64]
    constant_velocity: NDArray[np.bool_]
    phase: NDArray[np.int8]
    ts: float
    waypoints: FloatArray
    segments: tuple[PathSegment, ...]

    @property
    def duration(self) -> float:
        """Time of the last sample [s]."""
        return float(self.t[-1])

    def __len__(self) -> int:
        return int(self.t.shape[0])


def paper_validation_waypoints() -> FloatArray:
    """Waypoints of the validation trajectory of the paper (Section 4).

    The motion stays in the square ``x, y in [0.015, 0.055]`` m: start at
    (0.015, 0.015), move +y to (0.015, 0.055), diagonally +x/-y to (0.055, 0.015),
    +y to (0.055, 0.055), and finally return (diagonally) to the start (0.015, 0.015).
    Returns a (5 x 2) array [m].
    """
    return np.array(
        [
            [0.015, 0.015],
            [0.015, 0.055],
            [0.055, 0.015],
            [0.055, 0.055],
            [0.015, 0.015],
        ],
        dtype=np.float64,
    )


def _dwell_samples(duration: float, ts: float, name: str) -> int:
    return round_up_to_samples(nonnegative_number(duration, name, "xy_path"), ts)


def _checked_waypoints(
    waypoints: ArrayLike,
    stage_range: tuple[tuple[float, float], tuple[float, float]],
    where: str,
) -> np.ndarray:
    """``waypoints`` as a finite (K x 2) array [m], K >= 2, each inside ``stage_range``
    ``((xmin, xmax), (ymin, ymax))``; else a NapasError naming the first bad one."""
    points = np.asarray(waypoints, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise NapasError(f"{where}: waypoints must be a (K x 2) array, got shape {points.shape}")
    if points.shape[0] < 2:
        raise NapasError(f"{where}: need at least 2 waypoints, got {points.shape[0]}")
    if not np.all(np.isfinite(points)):
        bad = int(np.argwhere(~np.isfinite(points))[0, 0])
        raise NapasError(f"{where}: waypoint {bad} is not finite: {points[bad].tolist()}")
    try:
        (xmin, xmax), (ymin, ymax) = ((float(lo), float(hi)) for lo, hi in stage_range)
    except (TypeError, ValueError):
        raise NapasError(
            f"{where}: stage_range must be ((xmin, xmax), (ymin, ymax)), got {stage_range!r}"
        ) from None
    if not (xmin < xmax and ymin < ymax):
        raise NapasError(f"{where}: stage_range must have min < max per axis, got {stage_range!r}")
    for i, (x, y) in enumerate(points):
        if not (xmin <= x <= xmax and ymin <= y <= ymax):
            raise NapasError(
                f"{where}: waypoint {i} ({x:g}, {y:g}) m is outside the stage range "
                f"x in [{xmin:g}, {xmax:g}], y in [{ymin:g}, {ymax:g}] m"
            )
    return points


def _laid_out_moves(
    points: FloatArray, bounds: tuple[float, ...], ts: float, n_lead_in: int, n_dwell: int
) -> list[PathSegment]:
    """The moves ``points[i] -> points[i+1]`` (``bounds``: vmax, amax, jmax, dmax of
    :func:`fourth_order_profile`) on the timeline in whole samples of ``ts``:
    ``n_lead_in``, move 0, ``n_dwell``, move 1, ... A move of n samples occupies
    ``k = k0 .. k0+n-1`` and its end (at rest) is the first sample of whatever follows."""
    segments: list[PathSegment] = []
    cursor = n_lead_in
    for i in range(points.shape[0] - 1):
        start, end = points[i].copy(), points[i + 1].copy()
        length = float(np.hypot(*(end - start)))
        direction = (end - start) / length if length > 0.0 else np.zeros(2)
        profile = fourth_order_profile(length, *bounds, ts)
        segments.append(PathSegment(i, start, end, direction, length, profile, cursor * ts, cursor))
        cursor += profile.n_samples + (n_dwell if i < points.shape[0] - 2 else 0)
    return segments


def _sampled_moves(segments: list[PathSegment], t: FloatArray) -> dict[str, np.ndarray]:
    """The :class:`Trajectory` signals at ``t``: ``pos`` .. ``snap`` (T x 2), ``segment``,
    ``constant_velocity`` and ``phase`` (T,); between moves each sample rests at the last
    waypoint reached (before the first move at its start)."""
    n_samples = len(t)
    signals = {k: np.zeros((n_samples, 2)) for k in ("pos", "vel", "acc", "jerk", "snap")}
    segment = np.full(n_samples, -1, dtype=np.int64)
    constant_velocity = np.zeros(n_samples, dtype=bool)
    phase = np.full(n_samples, int(Phase.STANDSTILL), dtype=np.int8)
    signals["pos"][:] = segments[0].start
    for seg in segments:
        signals["pos"][seg.start_sample + seg.profile.n_samples :] = seg.end
    for seg in segments:
        n = seg.profile.n_samples
        if n == 0:
            continue
        _, s, ds, dds, ddds, dddds, profile_segment = seg.profile.sample()
        # Drop the profile's final rest sample: it belongs to the following block.
        window = slice(seg.start_sample, seg.start_sample + n)
        point = seg._to_plane(t[window], s[:n], ds[:n], dds[:n], ddds[:n], dddds[:n])
        for key, values in signals.items():
            values[window] = getattr(point, key)
        segment[window] = seg.index
        cruising = profile_segment[:n] == CONSTANT_VELOCITY_SEGMENT
        constant_velocity[window] = cruising
        phase[window] = np.where(cruising, Phase.CONSTANT_VELOCITY, Phase.ACCELERATING)
    return {**signals, "segment": segment, "constant_velocity": constant_velocity, "phase": phase}


def xy_path(
    waypoints: ArrayLike,
    vmax: float,
    amax: float,
    jmax: float,
    dmax: float,
    ts: float,
    dwell: float = 0.0,
    *,
    lead_in: float = 0.0,
    lead_out: float = 0.0,
    stage_range: tuple[tuple[float, float], tuple[float, float]] = DEFAULT_STAGE_RANGE,
) -> Trajectory:
    """Sampled x-y reference through ``waypoints`` with synchronised straight moves.

    Each move ``w_i -> w_{i+1}`` is a :func:`fourth_order_profile` of length
    ``L_i = ||w_{i+1} - w_i||`` (the bounds ``vmax .. dmax`` > 0 apply to the path
    coordinate), mapped onto the plane as ``pos = w_i + u_i s(t)`` with the unit direction
    ``u_i``, so both axes start and stop together.

    Timeline: ``lead_in`` standstill, move 0, ``dwell``, move 1, ..., move K-2,
    ``lead_out`` standstill, then one final rest sample (standstills rounded up to whole
    samples of ``ts`` > 0; a zero-length move takes no time). ``waypoints``: (K x 2) [m],
    K >= 2, all inside ``stage_range`` ``((xmin, xmax), (ymin, ymax))``.

    Raises:
        NapasError: malformed or out-of-range waypoints, non-positive bounds or ts,
            negative dwell.
    """
    where = "xy_path"
    points = _checked_waypoints(waypoints, stage_range, where)
    ts = nonnegative_number(ts, "ts (sampling time)", where)
    if ts == 0.0:
        raise NapasError(f"{where}: ts (sampling time) must be > 0 for a sampled trajectory")
    for value, name in ((vmax, "vmax"), (amax, "amax"), (jmax, "jmax"), (dmax, "dmax")):
        positive_number(value, name, where)
    n_dwell = _dwell_samples(dwell, ts, "dwell")
    n_lead_in = _dwell_samples(lead_in, ts, "lead_in")
    n_lead_out = _dwell_samples(lead_out, ts, "lead_out")
    segments = _laid_out_moves(points, (vmax, amax, jmax, dmax), ts, n_lead_in, n_dwell)
    last = segments[-1]
    t = np.arange(last.start_sample + last.profile.n_samples + n_lead_out + 1) * ts
    return Trajectory(
        t=t,
        **_sampled_moves(segments, t),
        ts=ts,
        waypoints=points.copy(),
        segments=tuple(segments),
    )
