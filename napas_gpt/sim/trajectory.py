"""Fourth-order (snap-limited) reference trajectories and x-y move sequences.

The point-to-point profile follows Lambrechts, Boerlage and Steinbuch (2005),
"Trajectory planning and feedforward design for electromechanical motion systems",
Control Engineering Practice 13(2), and its ``make4.m`` timing algorithm.

A symmetric fourth-order profile is a piecewise-constant snap (derivative of jerk)
``s(t)`` made of 15 segments with durations built from four phase times::

    segment   1   2   3   4   5   6   7   8   9  10  11  12  13  14  15
    duration  t1  t2  t1  t3  t1  t2  t1  t4  t1  t2  t1  t3  t1  t2  t1
    snap      +d   0  -d   0  -d   0  +d   0  -d   0  +d   0  +d   0  -d

``t1``: constant snap, ``t2``: constant jerk, ``t3``: constant acceleration,
``t4``: constant velocity; total time ``T = 8 t1 + 4 t2 + 2 t3 + t4``. With
``d`` the snap actually used, the peaks are

    jerk          J = d t1
    acceleration  A = d t1 (t1 + t2)
    velocity      V = d t1 (t1 + t2) (2 t1 + t2 + t3)
    distance      p = V (4 t1 + 2 t2 + t3 + t4)

(the last product is ``make4``'s ``c1 t3^2 + c2 t3 + c3 + t4 (...)`` factorised).
Position, velocity, acceleration, jerk and snap are evaluated from the exact
piecewise polynomials: the exact state is accumulated at segment boundaries and
each segment is a quartic Taylor polynomial about its start. The second half of the
move is evaluated through the profile's symmetry, ``p(T - tau) = p_end - p(tau)``,
``v(T - tau) = v(tau)``, ``a(T - tau) = -a(tau)``, ``j(T - tau) = j(tau)``,
``s(T - tau) = -s(tau)``, so the end position equals the commanded distance and the
end velocity, acceleration and jerk are exactly zero.

Multi-move x-y paths (:func:`xy_path`) run every straight or diagonal move as one
such profile along the move direction, so both axes start and stop together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.errors import NapasError, nonnegative_number, positive_number

__all__ = [
    "CONSTANT_VELOCITY_SEGMENT",
    "DEFAULT_STAGE_RANGE",
    "FourthOrderProfile",
    "PathSegment",
    "Phase",
    "Setpoint",
    "Trajectory",
    "fourth_order_profile",
    "paper_validation_waypoints",
    "xy_path",
]

#: Default admissible x and y range of the NAPAS translator, ``((xmin, xmax), (ymin, ymax))`` [m].
DEFAULT_STAGE_RANGE: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.11), (0.0, 0.11))

# Relative slack when rounding a duration up to whole samples: a duration that is a
# whole number of samples up to floating-point noise (0.15 / 1e-3 = 150.00000000000003)
# must not gain a spurious extra sample.
_SAMPLE_SLACK = 1e-9

# Continuous-time durations below this fraction of the snap phase t1 are rounding
# noise of make4's closed-form expressions and are set to zero.
_DURATION_TOL = 1e-12

# Snap sign of the 15 segments, in units of the snap d (see module docstring).
_SNAP_SIGNS = np.array([1, 0, -1, 0, -1, 0, 1, 0, -1, 0, 1, 0, 1, 0, -1], dtype=np.float64)

#: Index (0-based) of the constant-velocity segment among the 15 profile segments.
CONSTANT_VELOCITY_SEGMENT = 7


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


def _round_up_to_samples(duration: float, ts: float) -> int:
    """Smallest whole number of samples covering ``duration`` (make4's ``ceil(t/Ts)``)."""
    if duration <= 0.0:
        return 0
    return max(int(math.ceil(duration / ts - _SAMPLE_SLACK)), 0)


def _velocity_coefficient(t1: float, t2: float, t3: float) -> float:
    """Peak velocity per unit snap: ``V / d = t1 (t1 + t2) (2 t1 + t2 + t3)``."""
    return t1 * (t1 + t2) * (2.0 * t1 + t2 + t3)


def _distance_coefficient(t1: float, t2: float, t3: float, t4: float) -> float:
    """Distance per unit snap: ``p / d = (V / d) (4 t1 + 2 t2 + t3 + t4)``."""
    return _velocity_coefficient(t1, t2, t3) * (4.0 * t1 + 2.0 * t2 + t3 + t4)


def _make4_timing(
    p: float, v: float, a: float, j: float, d: float, ts: float
) -> tuple[float, float, float, float, float]:
    """Phase durations and snap of a symmetric 4th-order profile (``make4.m`` logic).

    ``p`` > 0 is the distance and ``v, a, j, d`` the bounds. Each phase time is first
    taken as large as the distance allows, then reduced if a lower-order bound would
    be violated: t1 from the snap bound and (in turn) the v, a and j bounds, t2 from the
    jerk bound reduced by the v and a bounds, t3 from the a bound reduced by the v bound,
    t4 from the remaining distance at peak velocity. For ``ts > 0`` each time is
    rounded up to whole samples and the snap ``dd`` lowered so the already fixed
    quantities still reach the distance. Returns ``(t1, t2, t3, t4, dd)``.
    """
    discrete = ts > 0.0
    dd = d

    def fix(duration: float) -> float:
        return _round_up_to_samples(duration, ts) * ts if discrete else duration

    # t1: constant-snap phase, largest value with the snap bound alone.
    t1 = fix((p / (8.0 * d)) ** 0.25)
    if discrete:
        dd = p / (8.0 * t1**4)
    if v < 2.0 * dd * t1**3:  # velocity bound violated
        t1 = fix((v / (2.0 * d)) ** (1.0 / 3.0))
        if discrete:
            dd = v / (2.0 * t1**3)
    if a < dd * t1**2:  # acceleration bound violated
        t1 = fix(math.sqrt(a / d))
        if discrete:
            dd = a / t1**2
    if j < dd * t1:  # jerk bound violated
        t1 = fix(j / d)
        if discrete:
            dd = j / t1
    d = dd  # t1 is fixed; dd is the new snap bound

    # t2: constant-jerk phase, positive real root of the cubic
    # p = d (8 t1^4 + 16 t1^3 t2 + 10 t1^2 t2^2 + 2 t1 t2^3) via Cardano.
    cardano_p = -(t1**2) / 9.0
    cardano_q = -(t1**3) / 27.0 - p / (4.0 * d * t1)
    discriminant = cardano_p**3 + cardano_q**2
    root = (-cardano_q + math.sqrt(max(discriminant, 0.0))) ** (1.0 / 3.0)
    t2 = root - cardano_p / root - 5.0 / 3.0 * t1
    t2 = _clean(t2, t1, discrete)
    if discrete:
        t2 = fix(t2)
        dd = p / _distance_coefficient(t1, t2, 0.0, 0.0)
    if v < dd * _velocity_coefficient(t1, t2, 0.0):  # velocity bound violated
        t2 = _clean(math.sqrt(t1**2 / 4.0 + v / d / t1) - 1.5 * t1, t1, discrete)
        if discrete:
            t2 = fix(t2)
            dd = v / _velocity_coefficient(t1, t2, 0.0)
    if a < dd * (t1**2 + t1 * t2):  # acceleration bound violated
        t2 = _clean(a / (d * t1) - t1, t1, discrete)
        if discrete:
            t2 = fix(t2)
            dd = a / (t1**2 + t1 * t2)
    d = dd  # t2 is fixed

    # t3: constant-acceleration phase, positive root of
    # p = d (c1 t3^2 + c2 t3 + c3).
    c1 = t1**2 + t1 * t2
    c2 = 6.0 * t1**3 + 9.0 * t1**2 * t2 + 3.0 * t1 * t2**2
    c3 = 8.0 * t1**4 + 16.0 * t1**3 * t2 + 10.0 * t1**2 * t2**2 + 2.0 * t1 * t2**3
    t3 = (-c2 + math.sqrt(max(c2**2 - 4.0 * c1 * (c3 - p / d), 0.0))) / (2.0 * c1)
    t3 = _clean(t3, t1, discrete)
    if discrete:
        t3 = fix(t3)
        dd = p / (c1 * t3**2 + c2 * t3 + c3)
    if v < dd * _velocity_coefficient(t1, t2, t3):  # velocity bound violated
        velocity_no_t3 = _velocity_coefficient(t1, t2, 0.0)
        t3 = _clean((v / d - velocity_no_t3) / c1, t1, discrete)
        if discrete:
            t3 = fix(t3)
            dd = v / _velocity_coefficient(t1, t2, t3)
    d = dd  # t3 is fixed

    # t4: constant-velocity phase covers the remaining distance at the velocity bound.
    t4 = (p - d * (c1 * t3**2 + c2 * t3 + c3)) / v
    t4 = _clean(t4, t1, discrete)
    if discrete:
        t4 = fix(t4)
    # Final snap so that the (possibly rounded) durations give exactly the distance;
    # in continuous time this only removes the rounding of the closed-form roots.
    dd = p / _distance_coefficient(t1, t2, t3, t4)
    return t1, t2, t3, t4, dd


def _clean(duration: float, t1: float, discrete: bool) -> float:
    """Clip closed-form rounding noise: negative or negligible durations become zero."""
    if duration < 0.0 or (not discrete and duration < _DURATION_TOL * t1):
        return 0.0
    return duration


@dataclass(frozen=True)
class FourthOrderProfile:
    """A symmetric snap-limited point-to-point profile (see module docstring).

    Peak values are magnitudes; their signs follow ``distance`` (negative distance runs
    the same profile backwards).

    Attributes:
        durations: ``(t1, t2, t3, t4)`` constant snap / jerk / acceleration / velocity
            phase durations [s].
        snap: snap magnitude actually used, ``<= dmax`` [m/s^4].
        velocity: peak velocity magnitude reached, ``<= vmax`` [m/s].
        acceleration: peak acceleration magnitude reached, ``<= amax`` [m/s^2].
        jerk: peak jerk magnitude reached, ``<= jmax`` [m/s^3].
        distance: signed travel [m].
        total_time: ``8 t1 + 4 t2 + 2 t3 + t4`` [s].
        ts: sampling time the durations are multiples of (0: continuous time) [s].
        bounds: ``(vmax, amax, jmax, dmax)`` as requested.
        sample_counts: ``(n1, n2, n3, n4)`` durations in samples (``ts > 0``), else None.
    """

    durations: tuple[float, float, float, float]
    snap: float
    velocity: float
    acceleration: float
    jerk: float
    distance: float
    total_time: float
    ts: float
    bounds: tuple[float, float, float, float]
    sample_counts: tuple[int, int, int, int] | None = None
    # Exact state (p, v, a, j) at the start of each of the first 8 segments (first
    # half, segment 8 cut at T/2) for a positive unit-direction move.
    _segment_starts: FloatArray = field(repr=False, compare=False, default=None)  # type: ignore[assignment]
    _segment_states: FloatArray = field(repr=False, compare=False, default=None)  # type: ignore[assignment]

    @property
    def n_samples(self) -> int:
        """Number of samples ``T / ts`` of the move (``ts > 0`` only)."""
        if self.sample_counts is None:
            raise NapasError("FourthOrderProfile.n_samples: profile is continuous-time (ts=0)")
        n1, n2, n3, n4 = self.sample_counts
        return 8 * n1 + 4 * n2 + 2 * n3 + n4

    def evaluate(
        self, t: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Exact ``(position, velocity, acceleration, jerk, snap)`` at times ``t`` [s].

        Segments are half-open ``[start, end)``; before ``t = 0`` the profile rests at 0
        and from ``t = T`` on at ``distance`` (snap, jerk, acceleration, velocity 0).
        """
        times = np.asarray(t, dtype=np.float64)
        total = self.total_time
        half = 0.5 * total
        mirrored = times > half
        tau = np.where(mirrored, total - times, times)
        index = _half_index(self._segment_starts, tau, mirrored)
        return self._from_first_half(times, tau, index, mirrored)

    def sample(self) -> tuple[FloatArray, ...]:
        """Samples at ``t_k = k ts``, ``k = 0 .. n_samples`` (includes the rest sample at T).

        Returns ``(t, position, velocity, acceleration, jerk, snap, segment)`` with
        ``segment`` the 0-based index (0..14) of the profile segment each sample lies in
        (-1 for the final rest sample). Segment membership is decided on whole sample
        counts, so samples on a phase boundary are labelled without rounding ambiguity.
        """
        if self.sample_counts is None:
            raise NapasError("FourthOrderProfile.sample: profile is continuous-time (ts=0)")
        n1, n2, n3, n4 = self.sample_counts
        n_total = self.n_samples
        k = np.arange(n_total + 1)
        durations_samples = np.array([n1, n2, n1, n3, n1, n2, n1, n4, n1, n2, n1, n3, n1, n2, n1])
        full_starts = np.concatenate(([0], np.cumsum(durations_samples)[:-1]))
        segment = np.searchsorted(full_starts, k, side="right") - 1
        segment[k >= n_total] = -1
        # Work in half-samples: T/2 = n_total/2 samples need not be a whole sample.
        mirrored = 2 * k > n_total
        k_tau = np.where(mirrored, n_total - k, k)
        half_starts = 2 * np.concatenate(([0], np.cumsum(durations_samples[:7])))
        index = _half_index(half_starts, 2 * k_tau, mirrored)
        times = k * self.ts
        tau = k_tau * self.ts
        pos, vel, acc, jerk, snap = self._from_first_half(times, tau, index, mirrored)
        return times, pos, vel, acc, jerk, snap, segment

    def _from_first_half(
        self,
        times: FloatArray,
        tau: FloatArray,
        index: NDArray[np.intp],
        mirrored: NDArray[np.bool_],
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        direction = math.copysign(1.0, self.distance)
        magnitude = abs(self.distance)
        starts = self._segment_starts
        states = self._segment_states
        h = tau - starts[index]
        p0, v0, a0, j0 = (states[index, i] for i in range(4))
        s0 = self.snap * _SNAP_SIGNS[index]
        snap = s0
        jerk = j0 + s0 * h
        acc = a0 + h * (j0 + h * s0 / 2.0)
        vel = v0 + h * (a0 + h * (j0 / 2.0 + h * s0 / 6.0))
        pos = p0 + h * (v0 + h * (a0 / 2.0 + h * (j0 / 6.0 + h * s0 / 24.0)))
        # Second half by symmetry about T/2 (see module docstring).
        pos = np.where(mirrored, magnitude - pos, pos)
        acc = np.where(mirrored, -acc, acc)
        snap = np.where(mirrored, -snap, snap)
        before = times < 0.0
        after = times >= self.total_time
        rest = before | after
        pos = np.where(before, 0.0, np.where(after, magnitude, pos))
        vel, acc, jerk, snap = (np.where(rest, 0.0, x) for x in (vel, acc, jerk, snap))
        # +0.0 turns the -0.0 of a mirrored zero into +0.0.
        return tuple(direction * x + 0.0 for x in (pos, vel, acc, jerk, snap))  # type: ignore[return-value]


def _half_index(starts: np.ndarray, tau: np.ndarray, mirrored: np.ndarray) -> NDArray[np.intp]:
    """First-half segment (0..7) of each ``tau``; a boundary hit from the mirrored side
    belongs to the later segment of the full profile, i.e. the earlier one of the first half."""
    first = np.searchsorted(starts, tau, side="right") - 1
    mirror = np.searchsorted(starts, tau, side="left") - 1
    return np.clip(np.where(mirrored, mirror, first), 0, 7)


def _first_half_states(
    durations: tuple[float, float, float, float], snap: float
) -> tuple[FloatArray, FloatArray]:
    """Exact (p, v, a, j) at the starts of segments 1..8 (segment 8 cut at T/2)."""
    t1, t2, t3, _ = durations
    lengths = [t1, t2, t1, t3, t1, t2, t1]
    starts = np.zeros(8)
    states = np.zeros((8, 4))
    p = v = a = j = 0.0
    time = 0.0
    for i, h in enumerate(lengths):
        starts[i] = time
        states[i] = (p, v, a, j)
        s = snap * _SNAP_SIGNS[i]
        p, v, a, j = (
            p + h * (v + h * (a / 2.0 + h * (j / 6.0 + h * s / 24.0))),
            v + h * (a + h * (j / 2.0 + h * s / 6.0)),
            a + h * (j + h * s / 2.0),
            j + h * s,
        )
        time += h
    starts[7] = time
    # Acceleration and jerk are zero here in exact arithmetic; drop the rounding residue
    # so the constant-velocity phase is exactly constant.
    states[7] = (p, v, 0.0, 0.0)
    return starts, states


def fourth_order_profile(
    distance: float,
    vmax: float,
    amax: float,
    jmax: float,
    dmax: float,
    ts: float = 0.0,
) -> FourthOrderProfile:
    """Plan a symmetric snap-limited move of ``distance`` (make4 algorithm).

    Args:
        distance: signed travel [m] (negative moves backwards).
        vmax, amax, jmax, dmax: velocity, acceleration, jerk and snap bounds (> 0)
            [m/s, m/s^2, m/s^3, m/s^4].
        ts: sampling time [s]; 0 plans in continuous time. With ``ts > 0`` all four
            durations are rounded up to whole samples and the snap is lowered so the
            distance is met exactly with the rounded durations (make4 semantics; make4's
            optional quantisation of the snap to a decimal grid is not done).

    Raises:
        NapasError: a bound not positive and finite, ``ts`` negative, distance not finite.
    """
    where = "fourth_order_profile"
    try:
        p_signed = float(distance)
    except (TypeError, ValueError):
        raise NapasError(f"{where}: distance must be a number, got {distance!r}") from None
    if not math.isfinite(p_signed):
        raise NapasError(f"{where}: distance must be finite, got {distance!r}")
    v = positive_number(vmax, "vmax (velocity bound)", where)
    a = positive_number(amax, "amax (acceleration bound)", where)
    j = positive_number(jmax, "jmax (jerk bound)", where)
    d = positive_number(dmax, "dmax (snap bound)", where)
    ts = nonnegative_number(ts, "ts (sampling time)", where)
    bounds = (v, a, j, d)
    p = abs(p_signed)

    if p == 0.0:
        durations = (0.0, 0.0, 0.0, 0.0)
        snap = 0.0
        counts: tuple[int, int, int, int] | None = (0, 0, 0, 0) if ts > 0 else None
    else:
        t1, t2, t3, t4, snap = _make4_timing(p, v, a, j, d, ts)
        if ts > 0:
            counts = tuple(round(x / ts) for x in (t1, t2, t3, t4))  # type: ignore[assignment]
            # Store durations as exact products so sample times k*ts line up with them.
            durations = tuple(n * ts for n in counts)  # type: ignore[assignment,union-attr]
        else:
            counts = None
            durations = (t1, t2, t3, t4)
    t1, t2, t3, t4 = durations
    starts, states = _first_half_states(durations, snap)
    return FourthOrderProfile(
        durations=durations,
        snap=snap,
        velocity=snap * _velocity_coefficient(t1, t2, t3),
        acceleration=snap * t1 * (t1 + t2),
        jerk=snap * t1,
        distance=p_signed,
        total_time=8.0 * t1 + 4.0 * t2 + 2.0 * t3 + t4,
        ts=ts,
        bounds=bounds,
        sample_counts=counts,
        _segment_starts=starts,
        _segment_states=states,
    )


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
    def phases(self) -> NDArray[np.int8]:
        """Alias of :attr:`phase`."""
        return self.phase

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
    return _round_up_to_samples(nonnegative_number(duration, name, "xy_path"), ts)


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
    ts = nonnegative_number(ts, "ts (sampling time)", where)
    if ts == 0.0:
        raise NapasError(f"{where}: ts (sampling time) must be > 0 for a sampled trajectory")
    for value, name in ((vmax, "vmax"), (amax, "amax"), (jmax, "jmax"), (dmax, "dmax")):
        positive_number(value, name, where)
    n_dwell = _dwell_samples(dwell, ts, "dwell")
    n_lead_in = _dwell_samples(lead_in, ts, "lead_in")
    n_lead_out = _dwell_samples(lead_out, ts, "lead_out")

    # Lay out the timeline in whole samples; a move of n samples occupies k = k0..k0+n-1
    # and its end (at rest) is the first sample of whatever follows.
    segments: list[PathSegment] = []
    cursor = n_lead_in
    for i in range(points.shape[0] - 1):
        start, end = points[i].copy(), points[i + 1].copy()
        length = float(np.hypot(*(end - start)))
        direction = (end - start) / length if length > 0.0 else np.zeros(2)
        profile = fourth_order_profile(length, vmax, amax, jmax, dmax, ts)
        segments.append(
            PathSegment(
                index=i,
                start=start,
                end=end,
                direction=direction,
                length=length,
                profile=profile,
                start_time=cursor * ts,
                start_sample=cursor,
            )
        )
        cursor += profile.n_samples
        if i < points.shape[0] - 2:
            cursor += n_dwell
    n_samples = cursor + n_lead_out + 1

    t = np.arange(n_samples) * ts
    signals = {k: np.zeros((n_samples, 2)) for k in ("pos", "vel", "acc", "jerk", "snap")}
    pos = signals["pos"]
    segment = np.full(n_samples, -1, dtype=np.int64)
    constant_velocity = np.zeros(n_samples, dtype=bool)
    phase = np.full(n_samples, int(Phase.STANDSTILL), dtype=np.int8)

    # Standstill everywhere first: each sample rests at the last waypoint reached.
    pos[:] = points[0]
    for seg in segments:
        pos[seg.start_sample + seg.profile.n_samples :] = seg.end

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

    return Trajectory(
        t=t,
        **signals,
        segment=segment,
        constant_velocity=constant_velocity,
        phase=phase,
        ts=ts,
        waypoints=points.copy(),
        segments=tuple(segments),
    )
