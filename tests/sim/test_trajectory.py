"""Tests for the 4th-order (Lambrechts / make4) profile and x-y paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from napas_gpt.errors import NapasError
from napas_gpt.sim.profile import fourth_order_profile
from napas_gpt.sim.trajectory import (
    DEFAULT_STAGE_RANGE,
    Phase,
    paper_validation_waypoints,
    xy_path,
)

SNAP_SIGNS = [1, 0, -1, 0, -1, 0, 1, 0, -1, 0, 1, 0, 1, 0, -1]
BOUND_RTOL = 1e-9


def reference_piecewise(profile):
    """Independent evaluation: all 15 segments integrated with numpy.polynomial.

    No symmetry is used, so this checks evaluate()'s mirrored second half as well.
    """
    t1, t2, t3, t4 = profile.durations
    lengths = [t1, t2, t1, t3, t1, t2, t1, t4, t1, t2, t1, t3, t1, t2, t1]
    direction = math.copysign(1.0, profile.distance)
    pieces = []
    start_time = 0.0
    state = [0.0, 0.0, 0.0, 0.0]  # p, v, a, j
    for sign, length in zip(SNAP_SIGNS, lengths):
        snap = np.polynomial.Polynomial([sign * profile.snap])
        jerk = snap.integ(k=state[3])
        acc = jerk.integ(k=state[2])
        vel = acc.integ(k=state[1])
        pos = vel.integ(k=state[0])
        pieces.append((start_time, length, (pos, vel, acc, jerk, snap)))
        state = [pos(length), vel(length), acc(length), jerk(length)]
        start_time += length

    def evaluate(t):
        out = np.zeros((5, len(t)))
        out[0] = np.where(t >= profile.total_time, abs(profile.distance), 0.0)
        starts = np.array([start for start, _, _ in pieces])
        # The last piece runs to total_time (the float sum of lengths may fall short).
        index = np.searchsorted(starts, t, side="right") - 1
        moving = (t >= 0.0) & (t < profile.total_time)
        for k, (start, _, polys) in enumerate(pieces):
            inside = moving & (index == k)
            for i, poly in enumerate(polys):
                out[i, inside] = poly(t[inside] - start)
        return direction * out

    return evaluate


def boundary_times(profile):
    t1, t2, t3, t4 = profile.durations
    lengths = [t1, t2, t1, t3, t1, t2, t1, t4, t1, t2, t1, t3, t1, t2, t1]
    return np.concatenate(([0.0], np.cumsum(lengths)))


def random_cases(n, seed):
    rng = np.random.default_rng(seed)

    def log_uniform(lo, hi):
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

    cases = []
    for _ in range(n):
        distance = log_uniform(1e-5, 0.5) * rng.choice([-1.0, 1.0])
        cases.append(
            (
                distance,
                log_uniform(0.005, 2.0),
                log_uniform(0.05, 50.0),
                log_uniform(1.0, 5e3),
                log_uniform(10.0, 1e6),
            )
        )
    return cases


RANDOM_CASES = random_cases(40, seed=1234)


def test_lambrechts_test_vector():
    profile = fourth_order_profile(1.0, 1.5, 5.0, 50.0, 1000.0, ts=0.0)
    np.testing.assert_allclose(profile.durations, (0.05, 0.05, 0.15, 0.216667), atol=1e-5)
    assert profile.total_time == pytest.approx(1.116667, abs=1e-5)
    assert profile.total_time == pytest.approx(sum(np.array([8, 4, 2, 1]) * profile.durations))
    # Every bound is active: v, a, j and snap are all reached.
    assert profile.velocity == pytest.approx(1.5, rel=1e-12)
    assert profile.acceleration == pytest.approx(5.0, rel=1e-12)
    assert profile.jerk == pytest.approx(50.0, rel=1e-12)
    assert profile.snap == pytest.approx(1000.0, rel=1e-12)


def test_test_vector_discrete_rounds_up_and_lowers_snap():
    profile = fourth_order_profile(1.0, 1.5, 5.0, 50.0, 1000.0, ts=1e-3)
    assert profile.sample_counts == (50, 50, 150, 217)
    assert profile.snap < 1000.0
    times, pos, vel, *_ = profile.sample()
    assert len(times) == profile.n_samples + 1
    assert pos[-1] == 1.0
    assert vel[-1] == 0.0


def check_profile(profile, distance, vmax, amax, jmax, dmax, ts):
    t1, t2, t3, t4 = profile.durations
    assert min(profile.durations) >= 0.0
    assert profile.total_time == pytest.approx(8 * t1 + 4 * t2 + 2 * t3 + t4, rel=1e-14)
    # Reported peaks respect the bounds.
    assert profile.velocity <= vmax * (1 + BOUND_RTOL)
    assert profile.acceleration <= amax * (1 + BOUND_RTOL)
    assert profile.jerk <= jmax * (1 + BOUND_RTOL)
    assert profile.snap <= dmax * (1 + BOUND_RTOL)
    if ts > 0:
        counts = np.array(profile.durations) / ts
        np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-9)
        assert profile.sample_counts == tuple(int(c) for c in np.round(counts))

    total = profile.total_time
    grid = np.concatenate((np.linspace(0.0, total, 2001), boundary_times(profile)))
    grid = np.sort(np.clip(grid, 0.0, total))
    pos, vel, acc, jerk, snap = profile.evaluate(grid)
    assert np.max(np.abs(vel)) <= vmax * (1 + BOUND_RTOL)
    assert np.max(np.abs(acc)) <= amax * (1 + BOUND_RTOL)
    assert np.max(np.abs(jerk)) <= jmax * (1 + BOUND_RTOL)
    assert np.max(np.abs(snap)) <= dmax * (1 + BOUND_RTOL)
    # Sampled peaks equal the reported ones (plateaus are on the grid via boundaries).
    assert np.max(np.abs(vel)) == pytest.approx(profile.velocity, rel=1e-9)
    assert np.max(np.abs(acc)) == pytest.approx(profile.acceleration, rel=1e-9)

    end = profile.evaluate(np.array([total, total + 1.0]))
    np.testing.assert_allclose(end[0], distance, rtol=1e-12, atol=0)
    for derivative in end[1:]:
        np.testing.assert_array_equal(derivative, 0.0)
    # Approaching the end from inside the move the state tends to rest continuously.
    just_before = profile.evaluate(np.array([total * (1 - 1e-12)]))
    assert just_before[0][0] == pytest.approx(distance, rel=1e-9)
    assert abs(just_before[1][0]) <= 1e-9 * vmax

    steps = np.diff(np.sign(distance) * pos)
    assert np.all(steps >= -1e-15 * abs(distance)), "position not monotone"

    reference = reference_piecewise(profile)(grid)
    scales = (abs(distance), vmax, amax, jmax, dmax)
    # A time known to one ulp of T shifts a quantity by (its rate) * eps * T; both
    # evaluations carry that, on top of the 1e-12 relative accuracy required.
    time_ulp = 8 * np.finfo(float).eps * total
    for i, (mine, ref) in enumerate(zip((pos, vel, acc, jerk), reference[:4])):
        atol = 1e-12 * scales[i] + time_ulp * scales[i + 1]
        np.testing.assert_allclose(mine, ref, rtol=0, atol=atol)


@pytest.mark.parametrize("ts", [0.0, 1e-3, 5e-4])
@pytest.mark.parametrize("case", range(len(RANDOM_CASES)))
def test_random_profiles_respect_bounds_and_end_exactly(case, ts):
    distance, vmax, amax, jmax, dmax = RANDOM_CASES[case]
    profile = fourth_order_profile(distance, vmax, amax, jmax, dmax, ts)
    check_profile(profile, distance, vmax, amax, jmax, dmax, ts)


def test_random_cases_cover_all_limiting_regimes():
    """The random set must exercise every make4 branch: each phase present and absent."""
    durations = np.array([fourth_order_profile(*case).durations for case in RANDOM_CASES])
    for phase in (1, 2, 3):  # t2, t3, t4
        assert np.any(durations[:, phase] == 0.0), f"no case without phase t{phase + 1}"
        assert np.any(durations[:, phase] > 0.0), f"no case with phase t{phase + 1}"


# (distance, vmax, amax, jmax, dmax) chosen so that exactly the named bounds are reached.
REGIMES = {
    "snap only": ((1e-6, 1.0, 10.0, 1e3, 1e5), (True, False, False, False)),
    "jerk": ((1e-3, 1.0, 10.0, 100.0, 1e5), (True, False, False, True)),
    "acceleration": ((1e-2, 1.0, 1.0, 100.0, 1e5), (True, False, True, True)),
    "velocity in jerk phase": ((0.1, 0.01, 10.0, 100.0, 1e5), (True, True, False, True)),
    "velocity in snap phase": ((0.1, 0.01, 10.0, 1e4, 1e5), (True, True, False, False)),
    "all": ((1.0, 1.5, 5.0, 50.0, 1e3), (True, True, True, True)),
}


@pytest.mark.parametrize("ts", [0.0, 5e-4])
@pytest.mark.parametrize("regime", list(REGIMES))
def test_regimes_reach_exactly_the_limiting_bounds(regime, ts):
    (distance, vmax, amax, jmax, dmax), reached = REGIMES[regime]
    profile = fourth_order_profile(distance, vmax, amax, jmax, dmax, ts)
    check_profile(profile, distance, vmax, amax, jmax, dmax, ts)
    if ts == 0.0:
        peaks = (profile.snap, profile.velocity, profile.acceleration, profile.jerk)
        bounds = (dmax, vmax, amax, jmax)
        for name, peak, bound, hit in zip(("snap", "v", "a", "j"), peaks, bounds, reached):
            if hit:
                assert peak == pytest.approx(bound, rel=1e-9), f"{name} bound not reached"
            else:
                assert peak < bound * (1 - 1e-6), f"{name} bound reached unexpectedly"


def test_negative_distance_is_mirror_image():
    forward = fourth_order_profile(0.03, 0.05, 0.5, 20.0, 2000.0, ts=5e-4)
    backward = fourth_order_profile(-0.03, 0.05, 0.5, 20.0, 2000.0, ts=5e-4)
    assert backward.durations == forward.durations
    t = np.linspace(-0.1, forward.total_time + 0.1, 777)
    for f, b in zip(forward.evaluate(t), backward.evaluate(t)):
        np.testing.assert_array_equal(b, -f)


def test_derivatives_are_consistent():
    profile = fourth_order_profile(0.04, 0.05, 0.5, 20.0, 2000.0)
    t = np.linspace(0.01, profile.total_time - 0.01, 301)
    h = 1e-5
    values = profile.evaluate(t)
    plus, minus = profile.evaluate(t + h), profile.evaluate(t - h)
    # Central differences err by h^2/6 times the bound on the third derivative, or by
    # ~h times the snap jump across a snap discontinuity (acceleration -> jerk).
    for order, tolerance in ((0, 20.0 * h**2), (1, 2000.0 * h**2), (2, 2000.0 * h)):
        derivative = (plus[order] - minus[order]) / (2 * h)
        np.testing.assert_allclose(derivative, values[order + 1], rtol=0, atol=tolerance + 1e-9)


def test_sample_labels_segments_on_whole_samples():
    profile = fourth_order_profile(1.0, 1.5, 5.0, 50.0, 1000.0, ts=1e-3)
    times, pos, vel, acc, jerk, snap, segment = profile.sample()
    n1, n2, n3, n4 = profile.sample_counts
    lengths = [n1, n2, n1, n3, n1, n2, n1, n4, n1, n2, n1, n3, n1, n2, n1]
    expected = np.repeat(np.arange(15), lengths)
    np.testing.assert_array_equal(segment[:-1], expected)
    assert segment[-1] == -1
    np.testing.assert_array_equal(snap[:-1], profile.snap * np.repeat(SNAP_SIGNS, lengths))
    # sample() and evaluate() agree on everything continuous.
    for a, b in zip((pos, vel, acc, jerk), profile.evaluate(times)[:4]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * max(1.0, np.max(np.abs(b))))


def test_zero_distance_profile():
    profile = fourth_order_profile(0.0, 1.0, 1.0, 1.0, 1.0, ts=1e-3)
    assert profile.total_time == 0.0
    assert profile.n_samples == 0
    pos, vel, *_ = profile.evaluate([0.0, 1.0])
    np.testing.assert_array_equal(pos, 0.0)
    np.testing.assert_array_equal(vel, 0.0)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"vmax": 0.0}, "vmax"),
        ({"amax": -1.0}, "amax"),
        ({"jmax": float("nan")}, "jmax"),
        ({"dmax": float("inf")}, "dmax"),
        ({"ts": -1e-3}, "ts"),
        ({"distance": float("nan")}, "distance"),
    ],
)
def test_profile_rejects_bad_input(kwargs, name):
    args = {"distance": 0.1, "vmax": 1.0, "amax": 1.0, "jmax": 10.0, "dmax": 100.0, "ts": 0.0}
    args.update(kwargs)
    with pytest.raises(NapasError, match=name):
        fourth_order_profile(**args)


BOUNDS = {"vmax": 0.05, "amax": 0.5, "jmax": 20.0, "dmax": 2000.0}


def test_paper_validation_waypoints():
    points = paper_validation_waypoints()
    np.testing.assert_array_equal(
        points,
        [[0.015, 0.015], [0.015, 0.055], [0.055, 0.015], [0.055, 0.055], [0.015, 0.015]],
    )
    assert points.min() == 0.015 and points.max() == 0.055


def test_xy_path_on_paper_trajectory():
    ts = 5e-4
    trajectory = xy_path(paper_validation_waypoints(), ts=ts, dwell=0.25, **BOUNDS)
    n = len(trajectory)
    for name in ("pos", "vel", "acc", "jerk", "snap"):
        array = getattr(trajectory, name)
        assert array.shape == (n, 2) and array.dtype == np.float64
    np.testing.assert_allclose(trajectory.t, np.arange(n) * ts, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(trajectory.pos[0], [0.015, 0.015])
    np.testing.assert_array_equal(trajectory.pos[-1], [0.015, 0.015])
    assert np.all((trajectory.pos >= 0.015 - 1e-15) & (trajectory.pos <= 0.055 + 1e-15))
    assert set(np.unique(trajectory.segment)) == {-1, 0, 1, 2, 3}

    speed = np.hypot(*trajectory.vel.T)
    assert speed.max() <= BOUNDS["vmax"] * (1 + BOUND_RTOL)
    assert np.hypot(*trajectory.acc.T).max() <= BOUNDS["amax"] * (1 + BOUND_RTOL)

    for seg in trajectory.segments:
        inside = trajectory.segment == seg.index
        # A move occupies exactly its profile's samples and ends on its waypoint.
        assert np.count_nonzero(inside) == seg.profile.n_samples
        after = seg.start_sample + seg.profile.n_samples
        np.testing.assert_array_equal(trajectory.pos[after], seg.end)
        np.testing.assert_array_equal(trajectory.pos[seg.start_sample], seg.start)
        # Synchronised axes: velocity is parallel to the move direction throughout.
        vel = trajectory.vel[inside]
        cross = vel[:, 0] * seg.direction[1] - vel[:, 1] * seg.direction[0]
        np.testing.assert_allclose(cross, 0.0, atol=1e-15)
        moving_axes = np.abs(seg.direction) > 0
        axis_moving = np.abs(trajectory.vel[inside][:, moving_axes]) > 0
        assert np.all(axis_moving == axis_moving[:, :1]), "axes do not start/stop together"

    standstill = trajectory.segment == -1
    np.testing.assert_array_equal(trajectory.vel[standstill], 0.0)
    np.testing.assert_array_equal(trajectory.acc[standstill], 0.0)
    np.testing.assert_array_equal(trajectory.phase[standstill], Phase.STANDSTILL)
    np.testing.assert_array_equal(trajectory.phase[~standstill] > 0, True)
    np.testing.assert_array_equal(
        trajectory.constant_velocity, trajectory.phase == Phase.CONSTANT_VELOCITY
    )
    # Constant-velocity samples really move at constant peak speed, zero acceleration.
    cruising = trajectory.constant_velocity
    assert cruising.any()
    np.testing.assert_array_equal(trajectory.acc[cruising], 0.0)
    peak = np.array([trajectory.segments[i].profile.velocity for i in trajectory.segment[cruising]])
    np.testing.assert_allclose(speed[cruising], peak, rtol=1e-12)
    # Dwell between moves: 0.25 s = 500 standstill samples between each pair.
    gaps = np.diff(np.flatnonzero(np.diff(standstill.astype(int)) != 0))
    assert 500 in gaps


def test_xy_path_segment_evaluate_matches_samples():
    trajectory = xy_path(paper_validation_waypoints(), ts=1e-3, **BOUNDS)
    seg = trajectory.segments[1]  # diagonal
    window = slice(seg.start_sample, seg.start_sample + seg.profile.n_samples)
    point = seg.evaluate(trajectory.t[window])
    np.testing.assert_allclose(point.pos, trajectory.pos[window], rtol=0, atol=1e-15)
    np.testing.assert_allclose(point.vel, trajectory.vel[window], rtol=0, atol=1e-15)


def test_xy_path_lead_in_out_and_repeated_waypoint():
    points = [[0.02, 0.02], [0.02, 0.02], [0.03, 0.02]]
    trajectory = xy_path(points, ts=1e-3, lead_in=0.01, lead_out=0.02, dwell=0.0, **BOUNDS)
    assert trajectory.segments[0].profile.n_samples == 0
    assert np.all(trajectory.segment[:10] == -1)
    assert np.all(trajectory.segment[-21:] == -1)
    assert trajectory.segment[10] == 1


@pytest.mark.parametrize(
    ("waypoints", "kwargs", "match"),
    [
        ([[0.01, 0.01]], {}, "at least 2"),
        ([[0.01, 0.01], [0.2, 0.01]], {}, "waypoint 1"),
        ([[0.01, 0.01], [0.02, 0.01]], {"stage_range": ((0.015, 0.05), (0.0, 0.1))}, "waypoint 0"),
        ([[0.01, 0.01], [0.02, np.nan]], {}, "not finite"),
        ([0.01, 0.02], {}, "K x 2"),
        ([[0.01, 0.01], [0.02, 0.01]], {"ts": 0.0}, "ts"),
        ([[0.01, 0.01], [0.02, 0.01]], {"ts": -1e-3}, "ts"),
        ([[0.01, 0.01], [0.02, 0.01]], {"vmax": 0.0}, "vmax"),
        ([[0.01, 0.01], [0.02, 0.01]], {"dwell": -1.0}, "dwell"),
    ],
)
def test_xy_path_rejects_bad_input(waypoints, kwargs, match):
    args = {"ts": 1e-3, **BOUNDS}
    args.update(kwargs)
    with pytest.raises(NapasError, match=match):
        xy_path(waypoints, **args)


def test_default_stage_range():
    assert DEFAULT_STAGE_RANGE == ((0.0, 0.11), (0.0, 0.11))
