"""The closed-loop log container (napas_gpt.data.log)."""

import numpy as np
import pytest

from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError


def _log(n: int = 10, fs: float = 100.0) -> ClosedLoopLog:
    rng = np.random.default_rng(0)
    t = np.arange(n) / fs
    # Positions and pose at the stage's scales (m, and um at the air mounts).
    ref, q, q_cm, f_fb, f_ff = (rng.standard_normal((n, 6)) for _ in range(5))
    return ClosedLoopLog(
        t, 0.01 * ref, 0.01 * q, 1e-6 * q_cm, f_fb, f_ff, meta={"sample_rate": fs}, source="log.npz"
    )


def test_window_keeps_the_samples_and_times_in_it():
    log = _log()
    w = log.window(0.03, 0.07)
    np.testing.assert_array_equal(w.t, log.t[3:7])
    np.testing.assert_array_equal(w.f_fb, log.f_fb[3:7])
    np.testing.assert_array_equal(w.q_cm, log.q_cm[3:7])
    assert w.sample_rate == log.sample_rate
    assert w.source == "log.npz[0.03..0.07 s]"


def test_window_outside_the_log_is_a_one_line_error():
    with pytest.raises(NapasError, match=r"log.npz: the window \[5.0, 6.0\) s holds fewer"):
        _log().window(5.0, 6.0)


def test_a_dropout_is_nan_but_inf_or_a_dead_channel_is_refused():
    """NaN samples are dropouts (kept); an Inf sample or a column NaN throughout is an error
    naming the channel, the column (1-based) and, for Inf, the first sample."""
    rng = np.random.default_rng(0)
    n, fs = 10, 100.0
    t = np.arange(n) / fs

    def make(q: np.ndarray) -> ClosedLoopLog:
        ref, q_cm, f_fb, f_ff = (rng.standard_normal((n, 6)) for _ in range(4))
        return ClosedLoopLog(t, 0.01 * ref, q, 1e-6 * q_cm, f_fb, f_ff, {"sample_rate": fs}, "l")

    q = 0.01 * rng.standard_normal((n, 6))
    q[3, 2] = np.nan
    assert np.isnan(make(q).q[3, 2])
    q[5, 4] = np.inf
    with pytest.raises(
        NapasError, match=r"^l: 'q' has 1 infinite value\(s\), the first at sample 5 column 5"
    ):
        make(q)
    q = 0.01 * rng.standard_normal((n, 6))
    q[:, 1] = np.nan
    with pytest.raises(NapasError, match=r"^l: 'q' column\(s\) \[2\] are NaN in every sample"):
        make(q)


@pytest.mark.parametrize(
    ("channel", "scale", "expect"),
    [
        ("q", 50.0, "'q' x, y, z reach 5"),
        ("ref", 50.0, "'ref' x, y, z reach 5"),
        ("q_cm", 0.1, "'q_cm' column"),
    ],
)
def test_positions_in_mm_or_a_pose_off_air_mount_scale_are_refused(channel, scale, expect):
    n, fs = 10, 100.0
    chans = {k: np.zeros((n, 6)) for k in ("ref", "q", "q_cm", "f_fb", "f_ff")}
    chans[channel][:, 0] = scale
    with pytest.raises(NapasError, match="^l: " + expect):
        ClosedLoopLog(np.arange(n) / fs, **chans, meta={"sample_rate": fs}, source="l")
