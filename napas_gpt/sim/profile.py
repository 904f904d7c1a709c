"""Fourth-order (snap-limited) point-to-point profiles: the moves every reference is made of.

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

The paths built of such moves are in :mod:`napas_gpt.sim.trajectory`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.errors import NapasError, finite_number, nonnegative_number, positive_number

__all__ = [
    "CONSTANT_VELOCITY_SEGMENT",
    "FourthOrderProfile",
    "fourth_order_profile",
    "round_up_to_samples",
]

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


def round_up_to_samples(duration: float, ts: float) -> int:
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
    rounded up to whole samples and the snap lowered so the already fixed quantities
    still reach the distance; each phase hands the next the snap it fixed. Returns
    ``(t1, t2, t3, t4, snap)``.
    """
    t1, d = _snap_phase(p, v, a, j, d, ts)
    t2, d = _jerk_phase(p, v, a, t1, d, ts)
    t3, d = _acceleration_phase(p, v, t1, t2, d, ts)
    # t4: constant-velocity phase covers the remaining distance at the velocity bound.
    t4 = _clean((p - d * _ramp_distance_coefficient(t1, t2, t3)) / v, t1, ts > 0.0)
    if ts > 0.0:
        t4 = _fix(t4, ts)
    # Final snap so that the (possibly rounded) durations give exactly the distance;
    # in continuous time this only removes the rounding of the closed-form roots.
    return t1, t2, t3, t4, p / _distance_coefficient(t1, t2, t3, t4)


def _ramp_coefficients(t1: float, t2: float) -> tuple[float, float, float]:
    """make4's ``(c1, c2, c3)``: distance per unit snap of the moves without a
    constant-velocity phase is ``c1 t3^2 + c2 t3 + c3``."""
    c1 = t1**2 + t1 * t2
    c2 = 6.0 * t1**3 + 9.0 * t1**2 * t2 + 3.0 * t1 * t2**2
    c3 = 8.0 * t1**4 + 16.0 * t1**3 * t2 + 10.0 * t1**2 * t2**2 + 2.0 * t1 * t2**3
    return c1, c2, c3


def _ramp_distance_coefficient(t1: float, t2: float, t3: float) -> float:
    """``c1 t3^2 + c2 t3 + c3``: distance per unit snap with ``t4 = 0``."""
    c1, c2, c3 = _ramp_coefficients(t1, t2)
    return c1 * t3**2 + c2 * t3 + c3


def _fix(duration: float, ts: float) -> float:
    """``duration`` rounded up to whole samples of ``ts`` (unchanged for ``ts`` = 0)."""
    return round_up_to_samples(duration, ts) * ts if ts > 0.0 else duration


def _fix_snap_time(duration: float, ts: float) -> float:
    """Like :func:`_fix`, but at least one sample: the profile divides by ``t1``, and a
    snap bound far above ``jmax / ts`` (no snap limit) gives a ``t1`` of a tiny fraction
    of a sample that the rounding slack would take to zero."""
    return max(_fix(duration, ts), ts) if ts > 0.0 else duration


def _snap_phase(p: float, v: float, a: float, j: float, d: float, ts: float) -> tuple[float, float]:
    """``(t1, snap)``: the constant-snap time, largest with the snap bound alone, then
    reduced in turn by the velocity, acceleration and jerk bounds."""
    discrete = ts > 0.0
    dd = d
    t1 = _fix_snap_time((p / (8.0 * d)) ** 0.25, ts)
    if discrete:
        dd = p / (8.0 * t1**4)
    if v < 2.0 * dd * t1**3:  # velocity bound violated
        t1 = _fix_snap_time((v / (2.0 * d)) ** (1.0 / 3.0), ts)
        if discrete:
            dd = v / (2.0 * t1**3)
    if a < dd * t1**2:  # acceleration bound violated
        t1 = _fix_snap_time(math.sqrt(a / d), ts)
        if discrete:
            dd = a / t1**2
    if j < dd * t1:  # jerk bound violated
        t1 = _fix_snap_time(j / d, ts)
        if discrete:
            dd = j / t1
    return t1, dd


def _jerk_phase(
    p: float, v: float, a: float, t1: float, d: float, ts: float
) -> tuple[float, float]:
    """``(t2, snap)``: the constant-jerk time, the positive real root of
    ``p = d (8 t1^4 + 16 t1^3 t2 + 10 t1^2 t2^2 + 2 t1 t2^3)`` (Cardano), then reduced
    by the velocity and acceleration bounds."""
    discrete = ts > 0.0
    dd = d
    cardano_p = -(t1**2) / 9.0
    cardano_q = -(t1**3) / 27.0 - p / (4.0 * d * t1)
    discriminant = cardano_p**3 + cardano_q**2
    root = (-cardano_q + math.sqrt(max(discriminant, 0.0))) ** (1.0 / 3.0)
    t2 = _clean(root - cardano_p / root - 5.0 / 3.0 * t1, t1, discrete)
    if discrete:
        t2 = _fix(t2, ts)
        dd = p / _distance_coefficient(t1, t2, 0.0, 0.0)
    if v < dd * _velocity_coefficient(t1, t2, 0.0):  # velocity bound violated
        t2 = _clean(math.sqrt(t1**2 / 4.0 + v / d / t1) - 1.5 * t1, t1, discrete)
        if discrete:
            t2 = _fix(t2, ts)
            dd = v / _velocity_coefficient(t1, t2, 0.0)
    if a < dd * (t1**2 + t1 * t2):  # acceleration bound violated
        t2 = _clean(a / (d * t1) - t1, t1, discrete)
        if discrete:
            t2 = _fix(t2, ts)
            dd = a / (t1**2 + t1 * t2)
    return t2, dd


def _acceleration_phase(
    p: float, v: float, t1: float, t2: float, d: float, ts: float
) -> tuple[float, float]:
    """``(t3, snap)``: the constant-acceleration time, the positive root of
    ``p = d (c1 t3^2 + c2 t3 + c3)``, then reduced by the velocity bound."""
    discrete = ts > 0.0
    dd = d
    c1, c2, c3 = _ramp_coefficients(t1, t2)
    t3 = (-c2 + math.sqrt(max(c2**2 - 4.0 * c1 * (c3 - p / d), 0.0))) / (2.0 * c1)
    t3 = _clean(t3, t1, discrete)
    if discrete:
        t3 = _fix(t3, ts)
        dd = p / _ramp_distance_coefficient(t1, t2, t3)
    if v < dd * _velocity_coefficient(t1, t2, t3):  # velocity bound violated
        velocity_no_t3 = _velocity_coefficient(t1, t2, 0.0)
        t3 = _clean((v / d - velocity_no_t3) / c1, t1, discrete)
        if discrete:
            t3 = _fix(t3, ts)
            dd = v / _velocity_coefficient(t1, t2, t3)
    return t3, dd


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
        opens_second_half = (times == half) & (self.durations[3] == 0.0)
        return self._from_first_half(times, tau, index, mirrored, opens_second_half)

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
        opens_second_half = (2 * k == n_total) & (n4 == 0)
        pos, vel, acc, jerk, snap = self._from_first_half(
            times, tau, index, mirrored, opens_second_half
        )
        return times, pos, vel, acc, jerk, snap, segment

    def _from_first_half(
        self,
        times: FloatArray,
        tau: FloatArray,
        index: NDArray[np.intp],
        mirrored: NDArray[np.bool_],
        opens_second_half: NDArray[np.bool_],
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """The profile at ``times`` from the first half's segment ``index`` at ``tau``.

        ``opens_second_half`` marks ``t = T/2`` without a constant-velocity phase: there
        segment 8 (snap ``-d``) begins, although the state is the first half's end.
        """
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
        snap = np.where(opens_second_half, self.snap * _SNAP_SIGNS[8], snap)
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
    p_signed = finite_number(distance, "distance", where)
    p = abs(p_signed)
    v = positive_number(vmax, "vmax (velocity bound)", where)
    a = positive_number(amax, "amax (acceleration bound)", where)
    j = positive_number(jmax, "jmax (jerk bound)", where)
    d = positive_number(dmax, "dmax (snap bound)", where)
    ts = nonnegative_number(ts, "ts (sampling time)", where)
    bounds = (v, a, j, d)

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
