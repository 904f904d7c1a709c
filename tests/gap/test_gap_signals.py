"""Signals of a log: NaN holding for filters, derivatives, valid-sample segments."""

from __future__ import annotations

import numpy as np

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap.signals import hold_nan, signals_from_log


def test_hold_nan_fills_forward_then_the_head():
    a = np.array([[np.nan, 1.0], [2.0, np.nan], [np.nan, np.nan], [5.0, 3.0]])
    out = hold_nan(a)
    assert np.array_equal(out, [[2.0, 1.0], [2.0, 1.0], [2.0, 1.0], [5.0, 3.0]])
    assert np.isnan(a[0, 0])  # a copy


def test_signals_of_a_ramp_and_a_dropout():
    fs, n = 2000.0, 2000
    t = np.arange(n) / fs
    ref = np.zeros((n, 6))
    ref[:, 0] = 0.01 * t  # 10 mm/s along x
    q = ref.copy()
    q[500:520] = np.nan
    z = np.zeros((n, 6))
    log = ClosedLoopLog(t, ref, q, z, z, z, {"sample_rate": fs})
    sig = signals_from_log(log, NAPAS_MASSES)
    assert np.allclose(sig.ref_vel[:, 0], 0.01) and np.allclose(sig.ref_acc, 0.0, atol=1e-9)
    assert np.all(np.isfinite(sig.q)) and sig.q[510, 0] == ref[499, 0]  # held, for filters
    # the measured (low-passed) velocity follows the ramp; the held dropout and the even-padded ends ring a little
    assert np.allclose(sig.velocity[100:400, 0], 0.01, rtol=0.02)
    assert np.allclose(sig.velocity[1000:1600, 0], 0.01, rtol=1e-3)
    assert sig.w.shape == (n, 8) and sig.ts == 1 / fs
