"""Tests for the 4th-order point-to-point profile module against independent oracles: exact
ZOH integration of the documented snap table (scipy), Simpson's rule (exact for the
profile's polynomials), closed-form make4 timings, dimensional analysis and exact fractions.

(The make4 test vector, bounds on random cases, regimes and the polynomial reference
evaluation are in ``test_trajectory.py``.)"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.optimize
import scipy.signal

from napas_gpt.errors import NapasError
from napas_gpt.sim.profile import (
    CONSTANT_VELOCITY_SEGMENT,
    fourth_order_profile,
    round_up_to_samples,
)

# Snap of the 15 segments in units of the snap d, as the module docstring tabulates it.
SNAP_TABLE = np.array([1, 0, -1, 0, -1, 0, 1, 0, -1, 0, 1, 0, 1, 0, -1], dtype=np.float64)

# (distance [m], vmax [m/s], amax [m/s^2], jmax [m/s^3], dmax [m/s^4], ts [s]): a round
# rate, an odd one (3.217 kHz) and a power-of-two one, forward and backward, with and
# without a constant-velocity phase.
DISCRETE_CASES = {
    "all phases, 1 kHz": (0.3, 0.25, 2.0, 40.0, 2000.0, 1e-3),
    "backward, 3.217 kHz": (-0.03, 0.05, 0.5, 20.0, 2000.0, 1.0 / 3217.0),
    "no constant velocity, 2^-10 s": (0.004, 0.05, 0.5, 20.0, 2000.0, 2.0**-10),
    "short, 5 kHz": (2e-4, 0.05, 0.5, 20.0, 2000.0, 2e-4),
}


def segment_lengths(profile) -> list[float]:
    """The 15 segment durations ``t1 t2 t1 t3 t1 t2 t1 t4 t1 t2 t1 t3 t1 t2 t1``."""
    t1, t2, t3, t4 = profile.durations
    return [t1, t2, t1, t3, t1, t2, t1, t4, t1, t2, t1, t3, t1, t2, t1]


def sample_lengths(profile) -> np.ndarray:
    """The 15 segment lengths in samples."""
    n1, n2, n3, n4 = profile.sample_counts
    return np.array([n1, n2, n1, n3, n1, n2, n1, n4, n1, n2, n1, n3, n1, n2, n1])


def documented_snap(profile) -> np.ndarray:
    """The snap at samples ``0 .. n-1`` from the docstring's table (direction included)."""
    signs = np.repeat(SNAP_TABLE, sample_lengths(profile))
    return math.copysign(profile.snap, profile.distance) * signs


def zoh_chain(profile) -> np.ndarray:
    """(n+1) x 4 states ``(p, v, a, j)`` at ``k ts`` of four integrators driven by the
    documented piecewise-constant snap: scipy's exact ZOH discretisation and dlsim."""
    a = np.diag(np.ones(3), 1)
    b = np.array([[0.0], [0.0], [0.0], [1.0]])
    system = scipy.signal.cont2discrete((a, b, np.eye(4), np.zeros((4, 1))), profile.ts, "zoh")
    _, states, _ = scipy.signal.dlsim(system, np.append(documented_snap(profile), 0.0))
    return states


def simpson_increments(profile, t: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(x(t_{i+1}) - x(t_i), integral of x' over [t_i, t_{i+1}])`` for x = position,
    velocity, acceleration, jerk. Within a segment v is cubic, a quadratic, j linear and
    s constant, so Simpson's rule (and the midpoint rule for s) integrates them exactly."""
    h = np.diff(t)
    values = profile.evaluate(t)
    middle = profile.evaluate(t[:-1] + h / 2)
    pairs = []
    for order in range(3):
        rate, rate_mid = values[order + 1], middle[order + 1]
        integral = h / 6 * (rate[:-1] + 4 * rate_mid + rate[1:])
        pairs.append((np.diff(values[order]), integral))
    pairs.append((np.diff(values[3]), h * middle[4]))
    return pairs


# --- round_up_to_samples ------------------------------------------------------------------


def test_round_up_to_samples_against_exact_fractions():
    """Away from whole samples the count is ``ceil(duration / ts)`` in exact rational
    arithmetic; zero and negative durations need no sample."""
    rng = np.random.default_rng(11)
    for _ in range(300):
        ts = float(rng.choice([1e-3, 5e-4, 1.0 / 3217.0, 2.0**-12]))
        duration = float(rng.uniform(0.0, 2.0))
        exact = Fraction(duration) / Fraction(ts)
        if abs(exact - round(exact)) < 1e-6:
            continue
        assert round_up_to_samples(duration, ts) == math.ceil(exact)
    assert round_up_to_samples(0.0, 1e-3) == 0
    assert round_up_to_samples(-0.5, 1e-3) == 0


@pytest.mark.parametrize("ts", [1e-3, 5e-4, 1.0 / 3217.0, 0.1])
def test_round_up_to_samples_keeps_whole_numbers(ts):
    """A whole number of samples, however it was rounded (``k * ts``, a running sum, or
    ``k / fs``), keeps its count; a part per million more takes one more."""
    total = 0.0
    for k in range(1, 400):
        total += ts
        for duration in (k * ts, total, k / (1.0 / ts)):
            assert round_up_to_samples(duration, ts) == k, (k, duration)
        assert round_up_to_samples(k * ts * (1 + 1e-6), ts) == k + 1


# --- exact kinematics ---------------------------------------------------------------------


@pytest.mark.parametrize("case", list(DISCRETE_CASES))
def test_samples_are_the_zoh_integral_of_the_documented_snap(case):
    """sample()'s position .. jerk equal four exact ZOH integrators driven by the snap table
    of the module docstring, so position, velocity and acceleration are the integrals (and so
    the derivatives) of each other, the move ends at rest at ``distance``, and ``t = k ts``."""
    profile = fourth_order_profile(*DISCRETE_CASES[case])
    times, pos, vel, acc, jerk, _, _ = profile.sample()
    n = profile.n_samples
    assert n == sample_lengths(profile).sum() and len(times) == n + 1
    np.testing.assert_array_equal(times, np.arange(n + 1) * profile.ts)
    oracle = zoh_chain(profile)
    scales = np.max(np.abs(oracle), axis=0)
    for i, mine in enumerate((pos, vel, acc, jerk)):
        np.testing.assert_allclose(mine, oracle[:, i], rtol=0, atol=1e-12 * scales[i])
    # at rest at the commanded distance: exactly (pos) and to rounding (the oracle)
    assert pos[-1] == profile.distance and vel[-1] == acc[-1] == jerk[-1] == 0.0
    assert np.all(np.abs(oracle[-1] - [profile.distance, 0, 0, 0]) <= 1e-12 * scales)


@pytest.mark.parametrize("ts", [0.0, 1e-3, 1.0 / 3217.0])
def test_derivatives_by_exact_quadrature(ts):
    """Increments of position, velocity, acceleration and jerk equal Simpson / midpoint
    integrals of velocity, acceleration, jerk and snap over sub-intervals of every segment
    (exact for these polynomials, so the tolerance is rounding only)."""
    profile = fourth_order_profile(0.3, 0.25, 2.0, 40.0, 2000.0, ts)
    edges = np.concatenate([[0.0], np.cumsum(segment_lengths(profile))])
    t = np.unique(np.concatenate([np.linspace(lo, hi, 9) for lo, hi in zip(edges, edges[1:])]))
    t = t[t < profile.total_time]  # evaluate() is at rest from T on
    scales = (profile.velocity, profile.acceleration, profile.jerk, profile.snap)
    for (increment, integral), scale in zip(simpson_increments(profile, t), scales):
        np.testing.assert_allclose(increment, integral, rtol=0, atol=1e-12 * scale)


def test_rest_before_and_after_the_move():
    """Before ``t = 0`` at 0 and from ``t = T`` on at ``distance``, every derivative zero."""
    profile = fourth_order_profile(-0.02, 0.05, 0.5, 20.0, 2000.0, ts=5e-4)
    t = np.array([-1.0, -1e-9, profile.total_time, profile.total_time + 3.0])
    pos, *derivatives = profile.evaluate(t)
    np.testing.assert_array_equal(pos, [0.0, 0.0, -0.02, -0.02])
    for x in derivatives:
        np.testing.assert_array_equal(x, 0.0)


@pytest.mark.parametrize("case", list(DISCRETE_CASES))
def test_constant_velocity_segment_is_exactly_constant(case):
    """Samples labelled :data:`CONSTANT_VELOCITY_SEGMENT` (n4 of them) move at exactly the
    peak velocity with no acceleration, jerk or snap; every other segment has a sample with
    nonzero acceleration or jerk."""
    profile = fourth_order_profile(*DISCRETE_CASES[case])
    _, _, vel, acc, jerk, snap, segment = profile.sample()
    cruise = segment == CONSTANT_VELOCITY_SEGMENT
    assert cruise.sum() == profile.sample_counts[3]
    if cruise.any():
        assert np.unique(vel[cruise]).size == 1
        peak = math.copysign(profile.velocity, profile.distance)
        assert vel[cruise][0] == pytest.approx(peak, rel=1e-12)
    for x in (acc, jerk, snap):
        np.testing.assert_array_equal(x[cruise], 0.0)
    for s in set(segment[(segment >= 0) & ~cruise]):
        inside = segment == s
        assert np.any(acc[inside] != 0.0) or np.any(jerk[inside] != 0.0), s


def test_half_open_segments_on_exact_boundaries():
    """With ``ts = 2^-10`` every boundary is exact: on it the snap is the later segment's
    (segments ``[start, end)``), also in the mirrored second half."""
    profile = fourth_order_profile(0.3, 0.25, 2.0, 40.0, 2000.0, ts=2.0**-10)
    assert min(profile.sample_counts) > 0
    starts = np.concatenate([[0], np.cumsum(sample_lengths(profile))[:-1]]) * profile.ts
    np.testing.assert_array_equal(profile.evaluate(starts)[4], profile.snap * SNAP_TABLE)


@pytest.mark.parametrize("ts", [2.0**-10, 1e-3])
def test_snap_at_mid_move_without_constant_velocity(ts):
    """No constant-velocity phase: T/2 starts segment 8 (snap -d), and sample() gives the
    documented snap table at every sample, matching the exact increments of the jerk."""
    profile = fourth_order_profile(0.004, 0.05, 0.5, 20.0, 2000.0, ts)
    assert profile.sample_counts[3] == 0
    _, _, _, _, jerk, snap, segment = profile.sample()
    half = profile.n_samples // 2
    assert segment[half] == 8
    np.testing.assert_allclose(np.diff(jerk), profile.ts * snap[:-1], atol=1e-9 * profile.jerk)
    np.testing.assert_array_equal(snap[:-1], documented_snap(profile))
    if ts == 2.0**-10:  # T / 2 exact: evaluate() at it is unambiguous
        assert profile.evaluate(0.5 * profile.total_time)[4] == -profile.snap


# --- timing -------------------------------------------------------------------------------


def distance_equation(t1: float, t2: float, t3: float, t4: float, d: float) -> float:
    """``p = V (4 t1 + 2 t2 + t3 + t4)``, ``V = d t1 (t1 + t2) (2 t1 + t2 + t3)`` (docstring)."""
    return d * t1 * (t1 + t2) * (2 * t1 + t2 + t3) * (4 * t1 + 2 * t2 + t3 + t4)


def closed_form_durations(p, v, a, j, d):
    """Continuous make4 phase times by regime, from the docstring's peak formulas alone:
    each phase is as long as the distance allows unless a bound stops it."""

    def solve(f):
        return scipy.optimize.brentq(f, 0.0, 100.0, xtol=1e-15, rtol=1e-15)

    # t1: snap only, else capped by v (V = 2 d t1^3), a (A = d t1^2) or j (J = d t1).
    t1 = min((p / (8 * d)) ** 0.25, (v / (2 * d)) ** (1 / 3), math.sqrt(a / d), j / d)
    # t2: constant jerk until the distance, V = v or A = a is reached.
    t2 = 0.0
    if t1 == j / d:
        t2_p = solve(lambda x: distance_equation(t1, x, 0, 0, d) - p)
        t2_v = solve(lambda x: d * t1 * (t1 + x) * (2 * t1 + x) - v)
        t2 = max(min(t2_p, t2_v, a / (d * t1) - t1), 0.0)
    # t3: constant acceleration (only if A = a) until the distance or V = v.
    t3 = 0.0
    if math.isclose(d * t1 * (t1 + t2), a, rel_tol=1e-12):
        t3_p = solve(lambda x: distance_equation(t1, t2, x, 0, d) - p)
        t3 = max(min(t3_p, v / a - 2 * t1 - t2), 0.0)
    # t4: the rest at V = v.
    peak = d * t1 * (t1 + t2) * (2 * t1 + t2 + t3)
    t4 = 0.0 if peak < v * (1 - 1e-12) else p / v - (4 * t1 + 2 * t2 + t3)
    return t1, t2, t3, max(t4, 0.0)


# (distance, vmax, amax, jmax, dmax): each regime of make4, none the make4 test vector.
TIMING_CASES = {
    "snap only": (2e-6, 1.0, 10.0, 1e3, 1e5),
    "velocity in the snap phase": (0.2, 0.005, 10.0, 1e4, 1e5),
    "acceleration in the snap phase": (0.05, 1.0, 0.5, 1e4, 1e5),
    "jerk": (3e-3, 1.0, 10.0, 50.0, 1e5),
    "velocity in the jerk phase": (0.2, 0.02, 10.0, 50.0, 1e5),
    "acceleration": (0.02, 1.0, 1.0, 50.0, 1e5),
    "all": (0.3, 0.25, 2.0, 40.0, 2000.0),
}


@pytest.mark.parametrize("case", list(TIMING_CASES))
def test_continuous_durations_match_the_closed_form_regimes(case):
    """Durations, total time ``8 t1 + 4 t2 + 2 t3 + t4`` and peaks agree with the docstring's
    formulas solved independently (brentq); in continuous time the snap is ``dmax``."""
    p, v, a, j, d = TIMING_CASES[case]
    profile = fourth_order_profile(p, v, a, j, d)
    want = closed_form_durations(p, v, a, j, d)
    np.testing.assert_allclose(profile.durations, want, rtol=1e-9, atol=1e-12 * want[0])
    assert profile.total_time == pytest.approx(np.dot([8, 4, 2, 1], want), rel=1e-9)
    assert profile.snap == pytest.approx(d, rel=1e-12)
    assert profile.jerk == pytest.approx(d * want[0], rel=1e-9)
    assert distance_equation(*profile.durations, profile.snap) == pytest.approx(p, rel=1e-12)


def test_the_cases_cover_every_regime():
    """The timing cases have every phase both present and absent."""
    durations = np.array([closed_form_durations(*c) for c in TIMING_CASES.values()])
    for phase in (1, 2, 3):
        assert np.any(durations[:, phase] == 0.0) and np.any(durations[:, phase] > 0.0)


def test_each_phase_runs_only_at_its_bound():
    """Time-optimal structure over random moves (continuous time): a constant-jerk phase only
    at ``J = jmax``, constant acceleration only at ``A = amax``, constant velocity only at
    ``V = vmax``; the snap is always ``dmax``."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        p, v, a, j, d = np.exp(
            rng.uniform(np.log([1e-5, 5e-3, 0.05, 1.0, 10.0]), np.log([0.5, 2.0, 50.0, 5e3, 1e6]))
        )
        profile = fourth_order_profile(p, v, a, j, d)
        _, t2, t3, t4 = profile.durations
        assert profile.snap == pytest.approx(d, rel=1e-12)
        if t2 > 0:
            assert profile.jerk == pytest.approx(j, rel=1e-9)
        if t3 > 0:
            assert profile.acceleration == pytest.approx(a, rel=1e-9)
        if t4 > 0:
            assert profile.velocity == pytest.approx(v, rel=1e-9)


@pytest.mark.parametrize("ts", [0.0, 5e-4])
def test_dimensional_analysis(ts):
    """SI consistency: scaling lengths by ``c`` scales position .. snap by ``c`` and keeps the
    timing; scaling time by ``lam`` (bounds ``v / lam .. d / lam^4``, ``ts lam``) stretches
    every duration by ``lam`` and keeps the sample counts."""
    base = np.array([0.03, 0.05, 0.5, 20.0, 2000.0])
    profile = fourth_order_profile(*base, ts=ts)
    # random times: none on a snap discontinuity, where rounding could pick either side
    t = np.random.default_rng(3).uniform(-0.1, 1.1, 400) * profile.total_time
    c = 1e3  # metres to millimetres
    milli = fourth_order_profile(*(base * c), ts=ts)
    np.testing.assert_allclose(milli.durations, profile.durations, rtol=1e-14)
    for mine, ref in zip(milli.evaluate(t), profile.evaluate(t)):
        np.testing.assert_allclose(mine, c * ref, rtol=1e-12, atol=1e-12 * c * np.abs(ref).max())
    lam = 3.0
    slow = fourth_order_profile(base[0], *(base[1:] / lam ** np.arange(1, 5)), ts=ts * lam)
    np.testing.assert_allclose(slow.durations, np.multiply(profile.durations, lam), rtol=1e-12)
    assert slow.sample_counts == profile.sample_counts
    for order, (mine, ref) in enumerate(zip(slow.evaluate(lam * t), profile.evaluate(t))):
        want = ref / lam**order
        np.testing.assert_allclose(mine, want, rtol=0, atol=1e-12 * np.abs(want).max())


# --- discrete-time planning ---------------------------------------------------------------


@pytest.mark.parametrize("case", list(DISCRETE_CASES))
def test_discrete_timing_is_whole_samples_with_a_lowered_snap(case):
    """Durations are exact multiples ``n ts`` of the counts, the move is never shorter than
    the continuous one, and the snap is lowered (``<= dmax``) so the distance equation holds."""
    p, v, a, j, d, ts = DISCRETE_CASES[case]
    profile = fourth_order_profile(p, v, a, j, d, ts)
    continuous = fourth_order_profile(p, v, a, j, d)
    assert profile.durations == tuple(n * ts for n in profile.sample_counts)
    assert profile.n_samples * ts == pytest.approx(profile.total_time, rel=1e-14)
    assert profile.total_time >= continuous.total_time
    assert profile.snap <= d
    assert distance_equation(*profile.durations, profile.snap) == pytest.approx(abs(p), rel=1e-12)


def test_huge_snap_bound_in_discrete_time():
    """dmax huge against jmax / ts is a valid (third-order-like) move: t1 is one sample."""
    profile = fourth_order_profile(0.1, 1.0, 10.0, 100.0, 1e15, ts=1e-3)
    assert profile.sample_counts[0] == 1 and profile.sample()[1][-1] == 0.1


# --- errors -------------------------------------------------------------------------------


@pytest.mark.parametrize("what", ["n_samples", "sample"])
def test_continuous_profile_has_no_samples(what):
    """``n_samples`` / ``sample()`` need ``ts > 0``: a one-line error saying so."""
    profile = fourth_order_profile(0.03, 0.05, 0.5, 20.0, 2000.0)
    assert profile.sample_counts is None
    with pytest.raises(NapasError) as err:
        getattr(profile, what) if what == "n_samples" else profile.sample()
    message = str(err.value)
    assert "\n" not in message and f"FourthOrderProfile.{what}" in message
    assert "continuous-time (ts=0)" in message


@pytest.mark.parametrize(
    ("kwargs", "names"),
    [
        ({"ts": float("nan")}, ("ts (sampling time)", "finite")),
        ({"ts": float("inf")}, ("ts (sampling time)", ">= 0")),
        ({"distance": float("-inf")}, ("distance", "finite")),
        ({"vmax": -float("inf")}, ("vmax (velocity bound)", "positive")),
        ({"jmax": "fast"}, ("jmax (jerk bound)", "'fast'")),
        ({"dmax": None}, ("dmax (snap bound)", "None")),
    ],
)
def test_bad_input_is_a_one_line_error_naming_the_argument(kwargs, names):
    args = {"distance": 0.1, "vmax": 1.0, "amax": 1.0, "jmax": 10.0, "dmax": 100.0, "ts": 1e-3}
    args.update(kwargs)
    with pytest.raises(NapasError) as err:
        fourth_order_profile(**args)
    message = str(err.value)
    assert "\n" not in message and message.startswith("fourth_order_profile: ")
    for name in names:
        assert name in message
