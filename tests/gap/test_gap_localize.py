"""Localization: phases from the reference, band powers, x-y map, pitch estimate."""

from __future__ import annotations

import math

import numpy as np
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap.localize import (
    _band_powers,
    by_band,
    by_space,
    derive_phases,
    display_band,
    estimate_pitch,
)
from napas_gpt.gap.noise import NoiseModel
from napas_gpt.gap.signals import signals_from_log
from napas_gpt.sim.trajectory import Phase
from napas_gpt.testing import validation_move


def test_phases_follow_the_reference():
    ts = 5e-4
    waypoints = np.array([[0.02, 0.02], [0.05, 0.02], [0.05, 0.05]])
    traj = validation_move(waypoints, ts, dwell=0.5, lead_in=0.2, lead_out=0.6)
    n = len(traj)
    ref = np.zeros((n, 6))
    ref[:, :2] = traj.pos
    log = ClosedLoopLog(
        t=traj.t,
        ref=ref,
        q=ref,
        q_cm=np.zeros((n, 6)),
        f_fb=np.zeros((n, 6)),
        f_ff=np.zeros((n, 6)),
        meta={"sample_rate": 1 / ts},
    )
    phase = derive_phases(signals_from_log(log, NAPAS_MASSES), settling_time=0.25)
    truth = traj.phase
    interior = np.ones(n, dtype=bool)
    # central differences smear a phase boundary by a sample or two
    edges = np.flatnonzero(np.diff(truth)) + 1
    for e in edges:
        interior[max(e - 3, 0) : e + 3] = False
    cv = truth == Phase.CONSTANT_VELOCITY
    assert np.all(phase[interior & cv] == 2)
    moving = truth != Phase.STANDSTILL
    assert np.all(np.isin(phase[interior & moving], (1, 2)))
    # settling: the first 0.25 s of each standstill after a move, then standstill
    ends = [seg.start_sample + seg.profile.n_samples for seg in traj.segments]
    for e in ends:
        assert np.all(phase[e + 3 : e + 495] == 3)
        assert phase[e + 510] == 0
    assert np.all(phase[: int(0.2 / ts) - 3] == 0)


def test_band_powers_add_up_to_the_mean_square():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((5000, 6)) + np.linspace(0, 1, 5000)[:, None]
    segs = [(0, 2000), (2300, 5000)]
    p = _band_powers(x, segs, 2000.0, [0, 1, 5, 20, 100, 2000.0])
    ms = np.concatenate([x[a:b] for a, b in segs]) ** 2
    assert np.allclose(p.sum(axis=0), ms.mean(axis=0), rtol=1e-10)


def test_by_band_reports_the_noise_share(controller):
    noise = NoiseModel(
        fs=2000.0,
        white=np.full(6, 1e-4),
        sensor=np.zeros(6),
        corner_hz=50.0,
        floor=np.zeros(6),
        band_hz=(20.0, 900.0),
        misfit=np.zeros(6),
    )
    rng = np.random.default_rng(2)
    # white noise of one-sided PSD 1e-4 N^2/Hz through A: variance ~ 1e-4 * fs / 4
    w = rng.standard_normal((20000, 6)) * math.sqrt(1e-4 * 1000.0)
    f = 0.5 * (w + np.roll(w, 1, axis=0))
    f[:, 2] += 0.5 * np.sin(2 * np.pi * 3.0 * np.arange(20000) / 2000.0)
    out = by_band(f, np.zeros_like(f), [(2, 20000)], 2000.0, noise)
    z = out["z"]
    assert z["1-5 Hz"]["excess_fraction"] > 0.99
    x = out["x"]
    assert abs(x[">100 Hz"]["force_rms"] / x[">100 Hz"]["noise_rms"] - 1.0) < 0.05


def test_space_map_bins_the_z_gap(controller):
    log = synthetic_log(controller)
    sig = signals_from_log(log, NAPAS_MASSES)
    fd = np.zeros((len(log), 6))
    fd[:, 2] = 100.0 * sig.q[:, 0]  # N per m of x
    space = by_space(sig, fd, [(0, len(log))], bin_size=0.005)
    x = np.asarray(space["x"])
    for row in space["mean"]:
        for i, v in enumerate(row):
            if v is not None:
                assert abs(v - 100.0 * x[i]) <= 100.0 * 0.0026


def test_pitch_estimate_recovers_the_ripple_pitch(controller):
    log = synthetic_log(controller, seconds=2.0)
    sig = signals_from_log(log, NAPAS_MASSES)
    k = 2 * math.pi / 0.027
    z = 2.4 * np.cos(k * sig.q[:, 0] + 0.4) + 1.1 * np.sin(k * sig.q[:, 1])
    pitch, r2 = estimate_pitch(sig, z, np.ones(len(z), dtype=bool))
    assert abs(pitch - 0.027) < 2e-4 and r2 > 0.999


def test_display_band_has_no_edge_spikes():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((4000, 1))
    y = display_band(x, [(0, 4000)], 2000.0, 100.0)
    assert np.abs(y[:50]).max() < 4 * np.std(y[1000:3000]) + 1e-12
