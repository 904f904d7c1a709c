"""Time bases: other rasters and decimated signals interpolated with a warning, a jittered
base made uniform, spans trimmed, optional signals defaulted (never a silent zero), and
non-monotonic time or gaps refused with the signal and the index."""

from __future__ import annotations

import numpy as np
import pytest
from lab_helpers import (
    assert_same_log,
    dspace_tree,
    random_log,
    simulink_array_tree,
    simulink_tree,
)

from napas_gpt.data.lab import LabDataWarning, read_log
from napas_gpt.data.lab.writers import save_mat
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError


def _ramp_log(n: int = 241, fs: float = 2000.0) -> ClosedLoopLog:
    """A log whose channels are linear in t (linear interpolation reproduces them)."""
    log = random_log(n=n, fs=fs)
    slope = np.linspace(0.1, 0.6, 6)
    for name, scale, offset in (("ref", 0.01, 0.0), ("q_cm", 1e-5, 0.0), ("f_ff", 1.0, 90.0)):
        setattr(log, name, offset + scale * np.outer(log.t, slope))
    return log


def test_dspace_raster_at_a_lower_rate_is_interpolated(tmp_path):
    log = _ramp_log()
    slow = slice(None, None, 10)  # the air-mount raster at 200 Hz
    tree = dspace_tree(log, cm_time=log.t[slow], cm=log.q_cm[slow])
    with pytest.warns(LabDataWarning, match=r"cm_x.*own time vector.*200 Hz.*interpolated"):
        got, report = read_log(save_mat(tmp_path / "d.mat", tree), "dspace_example")
    assert len(report.resampled) == 1 and "cm_zeta) on its own time vector" in report.resampled[0]
    np.testing.assert_allclose(got.q_cm, log.q_cm, rtol=1e-12, atol=1e-18)  # linear: exact
    np.testing.assert_array_equal(got.f_fb, log.f_fb)  # on the base: untouched
    assert "resampled:\n  - q_cm: 're:Airmount/.*x$'" in report.summary(got)


def test_simulink_array_on_its_own_decimated_time(tmp_path):
    log = _ramp_log()
    tree = simulink_array_tree(log)
    tree["cm_pose"] = log.q_cm[::4] * 1e6  # a To Workspace block with decimation 4
    tree["t_cm"] = log.t[::4, None]
    mapping = "simulink_array_example"
    with pytest.raises(
        NapasError, match=r"'cm_pose' for q_cm: has 61 samples.*'tout' has 241.*q_cm.time"
    ):
        read_log(save_mat(tmp_path / "a.mat", tree), mapping)
    from napas_gpt.data.lab.mapping import resolve_mapping

    cfg = resolve_mapping(mapping, "log").config("log")
    cfg.q_cm.time = "t_cm"
    with pytest.warns(LabDataWarning, match="interpolated"):
        got, _ = read_log(save_mat(tmp_path / "a.mat", tree), cfg)
    np.testing.assert_allclose(got.q_cm, log.q_cm, rtol=1e-12, atol=1e-18)


def test_jittered_time_base_is_made_uniform(tmp_path):
    log = _ramp_log()
    tree = simulink_tree(log)
    jitter = np.random.default_rng(3).uniform(-2e-6, 2e-6, len(log.t))
    jitter[[0, -1]] = 0.0
    for name in ("ref_pose", "meas_pose", "cm_pose", "ctrl_wrench"):
        tree[name]["time"] = (log.t + jitter)[:, None]
    slope = np.linspace(0.1, 0.6, 6)
    tree["ref_pose"]["signals"]["values"] = 1e3 * 0.01 * np.outer(log.t + jitter, slope)
    with pytest.warns(LabDataWarning, match="not uniformly sampled at 2000 Hz"):
        got, report = read_log(save_mat(tmp_path / "j.mat", tree), "simulink_example")
    np.testing.assert_allclose(got.t, log.t, atol=1e-15)
    np.testing.assert_allclose(got.ref, log.ref, rtol=1e-9, atol=1e-15)  # a ramp: exact
    assert report.resampled and "uniform" in report.resampled[0]


def test_signals_covering_less_time_trim_the_base(tmp_path):
    log = _ramp_log()
    tree = dspace_tree(log, cm_time=log.t[20:], cm=log.q_cm[20:])
    with pytest.warns(LabDataWarning, match="trimmed.*20 sample"):
        got, report = read_log(save_mat(tmp_path / "d.mat", tree), "dspace_example")
    assert len(got) == len(log) - 20 and got.t[0] == log.t[20]
    np.testing.assert_array_equal(got.f_fb, log.f_fb[20:])
    np.testing.assert_allclose(got.q_cm, log.q_cm[20:], rtol=1e-12)  # same stamps: um -> m only
    assert report.resampled == []


def test_missing_optional_signal_takes_its_default_with_a_warning(tmp_path):
    log = random_log()
    tree = simulink_tree(log)
    del tree["cm_pose"]  # no pose estimate logged
    with pytest.warns(
        LabDataWarning, match=r"q_cm: 'cm_pose.signals.values' is not in the file.*default 0"
    ):
        got, report = read_log(save_mat(tmp_path / "s.mat", tree), "simulink_example")
    assert np.all(got.q_cm == 0.0) and report.sources["q_cm"] == "default 0"
    assert "defaulted:\n  - q_cm" in report.summary(got)
    assert got.meta["import"]["defaulted"] == report.defaulted
    mapping = {"q_cm": {"source": None, "default": 1e-6}}
    with pytest.warns(LabDataWarning, match="no source in the mapping"):
        got, _ = read_log(save_mat(tmp_path / "c.npz.mat", {**log_arrays(log)}), mapping)
    assert np.all(got.q_cm == 1e-6)


def log_arrays(log: ClosedLoopLog) -> dict:
    import json

    out = {k: getattr(log, k) for k in ("t", "ref", "q", "q_cm", "f_fb", "f_ff")}
    out["meta"] = json.dumps(log.meta)
    return out


def test_non_monotonic_time_names_the_signal_and_index(tmp_path):
    log = random_log()
    tree = simulink_tree(log)
    t = log.t.copy()
    t[100] = t[98]
    tree["cm_pose"]["time"] = t[:, None]
    path = save_mat(tmp_path / "s.mat", tree)
    with pytest.raises(NapasError) as err:
        read_log(path, "simulink_example")
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and "'cm_pose.signals.values' for q_cm" in msg
    assert "not increasing at index 100 (MATLAB index 101)" in msg and "non-monotonic" in msg


def test_gap_larger_than_a_few_samples_is_an_error(tmp_path):
    log = random_log()
    tree = simulink_tree(log)
    t = log.t.copy()
    t[150:] += 10 / 2000.0  # ten samples lost
    for name in ("ref_pose", "meas_pose", "cm_pose", "ctrl_wrench"):
        tree[name]["time"] = t[:, None]
    with pytest.raises(
        NapasError, match=r"time jumps by 0.0055 s \(11.0 sample periods\) after index 149"
    ):
        read_log(save_mat(tmp_path / "g.mat", tree), "simulink_example")
    t = log.t.copy()
    t[150:] += 1 / 2000.0  # one lost sample: interpolated across, with a warning
    for name in ("ref_pose", "meas_pose", "cm_pose", "ctrl_wrench"):
        tree[name]["time"] = t[:, None]
    with pytest.warns(LabDataWarning, match="not uniformly sampled"):
        got, _ = read_log(save_mat(tmp_path / "g1.mat", tree), "simulink_example")
    assert len(got) == len(log) + 1


def test_sample_rate_from_the_mapping(tmp_path):
    log = random_log()
    path = save_mat(
        tmp_path / "s.mat", {k: v for k, v in simulink_tree(log).items() if k != "meta"}
    )
    got, _ = read_log(path, "simulink_example")
    assert got.sample_rate == 2000.0 and "controller" not in got.meta
    assert_same_log(got, log)
    with pytest.warns(LabDataWarning, match="not uniformly sampled at 1000 Hz"):
        got, _ = read_log(path, {"sample_rate": 1000.0, **_sl()})
    assert got.sample_rate == 1000.0 and len(got) == 120


def _sl() -> dict:
    from omegaconf import OmegaConf

    from napas_gpt.data.lab.mapping import resolve_mapping

    cfg = resolve_mapping("simulink_example", "log").config("log")
    out = OmegaConf.to_container(OmegaConf.structured(cfg))
    out.pop("sample_rate")
    return out


def test_a_clock_counts_clock_time_stamps_from_the_first_in_the_files_unit():
    """1.7e12 ms with 0.5 ms steps: (raw - first) / 1000 keeps every step at 0.5 ms; times
    of an ordinary log (starting at 5 s) are left as they are."""
    from napas_gpt.data.lab.timebase import Clock

    clock = Clock(1e-3)
    raw = 1.7e12 + 0.5 * np.arange(2001)
    t = clock.seconds(raw)
    assert t[0] == 0.0 and np.all(np.abs(np.diff(t) - 5e-4) < 1e-15)
    assert clock.origin_s == 1.7e9
    other = clock.seconds(raw[10:])  # every later vector on the same clock
    assert other[0] == t[10]
    plain = Clock(1.0)
    assert np.array_equal(plain.seconds(5.0 + np.arange(3.0)), 5.0 + np.arange(3.0))
    assert plain.origin_s == 0.0
