"""Every malformed case is one line naming the file, the signal and the problem: a missing
signal, wrong dimensions, a unit that cannot be parsed, non-monotonic time, a v7.3 file
without h5py, a MATLAB object; the script exits 2 with that line, never a traceback."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from lab_helpers import random_grid, random_log, simulink_tree
from mat_bytes import mcos, v5_file

from napas_gpt.data.lab import read_grid, read_log
from napas_gpt.data.lab.writers import save_csv, save_mat
from napas_gpt.errors import NapasError

ROOT = Path(__file__).resolve().parents[3]


def _error(path, mapping, read=read_log) -> str:
    with pytest.raises(NapasError) as err:
        read(path, mapping)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg, msg
    return msg


@pytest.fixture
def sl(tmp_path):
    """(log, tree) of a Simulink Structure With Time file (simulink_example.yaml)."""
    log = random_log()
    return log, simulink_tree(log)


def test_missing_signal(tmp_path, sl):
    log, tree = sl
    del tree["meas_pose"]
    msg = _error(save_mat(tmp_path / "a.mat", tree), "simulink_example")
    assert "signal 'meas_pose' for q: not found (missing signal)" in msg
    assert "the file has: ref_pose, cm_pose, ctrl_wrench" in msg


def test_missing_canonical_channel(tmp_path):
    log = random_log()
    arrays = {k: getattr(log, k) for k in ("t", "ref", "q", "q_cm", "f_fb")}
    path = tmp_path / "c.npz"
    np.savez(path, **arrays)
    assert "signal 'f_ff' for f_ff: not found (missing signal)" in _error(path, "canonical")


@pytest.mark.parametrize(
    ("change", "expect"),
    [
        (
            lambda t: t["meas_pose"]["signals"].update(
                values=t["meas_pose"]["signals"]["values"][:, :5]
            ),
            "signal 'meas_pose' for q: axes ['y', 'x', 'z', 'rz', 'ry', 'rx'] name 6 column(s), the source has 5 (wrong dimensions)",
        ),
        (
            lambda t: t["ref_pose"]["signals"].update(
                values=t["ref_pose"]["signals"]["values"][:, :4]
            ),
            "signal 'ref_pose' for ref: has 4 column(s), ref needs 6 (x, y, z, rx, ry, rz) (wrong dimensions",
        ),
        (
            lambda t: t["ctrl_wrench"]["signals"].update(
                values=t["ctrl_wrench"]["signals"]["values"][:, :9]
            ),
            "signal 'ctrl_wrench' for f_ff: columns [7, 8, 9, 10, 11, 12] but the source has 9 column(s) (wrong dimensions)",
        ),
        (
            lambda t: t["cm_pose"]["signals"].update(values=t["cm_pose"]["signals"]["values"][:-3]),
            "signal 'cm_pose.signals.values' for q_cm: has 237 samples but its time vector has 240 (wrong dimensions)",
        ),
    ],
)
def test_wrong_dimensions(tmp_path, sl, change, expect):
    _, tree = sl
    change(tree)
    assert expect in _error(save_mat(tmp_path / "a.mat", tree), "simulink_example")


def test_wrong_dimensions_of_a_grid(tmp_path):
    ds = random_grid()
    from lab_helpers import lab_grid_tree

    tree = lab_grid_tree(ds)
    tree["Fz_cmd"] = tree["Fz_cmd"][:-1]
    msg = _error(save_mat(tmp_path / "g.mat", tree), "lab_example", read_grid)
    assert "signal 'pos' for w has 60 rows but 'Fz_cmd' for fz has 59 (wrong dimensions)" in msg


@pytest.mark.parametrize(
    ("unit", "expect"),
    [
        ("furlong", "unit 'furlong' cannot be parsed (known: SI, "),
        (
            "mm",
            "unit 'mm' gives no unit for the angle column(s) 4, 5, 6; name one per dimension, e.g. unit: [mm, rad]",
        ),
        (["mm", "N"], "unit 'N' is a force, but the columns are length and angle columns"),
        (["mm", "mm", "mm", "mrad", "mrad", "kg"], "unit 'kg' cannot be parsed"),
        (
            ["mm", "mm", "mm", "mrad", "mrad", "mm"],
            "unit 'mm' of column 6 is a length, but that column is an angle",
        ),
    ],
)
def test_unit_that_cannot_be_used(tmp_path, sl, unit, expect):
    from napas_gpt.data.lab.mapping import resolve_mapping

    _, tree = sl
    cfg = resolve_mapping("simulink_example", "log").config("log")
    cfg.ref.unit = unit
    msg = _error(save_mat(tmp_path / "a.mat", tree), cfg)
    assert "signal 'ref_pose' for ref: " in msg and expect in msg


def test_non_monotonic_time(tmp_path, sl):
    log, tree = sl
    t = log.t.copy()
    t[[10, 11]] = t[[11, 10]]
    tree["ref_pose"]["time"] = t[:, None]
    msg = _error(save_mat(tmp_path / "a.mat", tree), "simulink_example")
    assert "time is not increasing at index 11 (MATLAB index 12)" in msg and "'ref_pose'" in msg


def test_time_column_of_csv_not_monotonic(tmp_path):
    log = random_log()
    from lab_helpers import csv_columns

    cols = csv_columns(log)
    cols["time"] = cols["time"].copy()
    cols["time"][5] = cols["time"][3]
    msg = _error(save_csv(tmp_path / "a.csv", cols), "csv_example")
    assert "time base 'time'" in msg and "index 5 (MATLAB index 6)" in msg


def test_v73_file_without_h5py(tmp_path, sl, monkeypatch):
    _, tree = sl
    path = save_mat(tmp_path / "a.mat", tree, "7.3")
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py -> ImportError
    msg = _error(path, "simulink_example")
    assert "is a MATLAB v7.3 (HDF5) file; reading it needs h5py (pip install h5py" in msg
    assert "-v7" in msg


def _mcos_mat(path: Path, name: str, classname: str) -> Path:
    """A v7 MAT-file holding one MCOS object (a timeseries, a Dataset) as MATLAB writes it:
    an mxOPAQUE element with the name, 'MCOS', the class and the object-reference matrix."""
    return v5_file(path, mcos(name, classname))


def test_matlab_object_v7(tmp_path):
    path = _mcos_mat(tmp_path / "obj.mat", "logsout", "Simulink.SimulationData.Dataset")
    msg = _error(path, {"ref": {"source": "logsout"}})
    assert "variable 'logsout' is a MATLAB Simulink.SimulationData.Dataset object" in msg
    assert "Save format to 'Structure With Time'" in msg and "-v7" in msg
    # a signal of another name: the missing-signal error names the object it cannot read
    msg = _error(path, "simulink_example")
    assert (
        "not found (missing signal)" in msg and "logsout (Simulink.SimulationData.Dataset)" in msg
    )


def test_matlab_old_style_object_and_v73_object(tmp_path):
    import h5py
    import scipy.io
    from scipy.io.matlab import MatlabObject

    rec = np.empty((1, 1), dtype=[("Time", object), ("Data", object)])
    rec[0, 0]["Time"] = np.zeros((3, 1))
    rec[0, 0]["Data"] = np.zeros((3, 1))
    path = tmp_path / "ts.mat"
    scipy.io.savemat(path, {"zpos": MatlabObject(rec, "timeseries")})
    msg = _error(path, {"ref": {"source": "zpos.Data"}})
    assert "variable 'zpos' is a MATLAB timeseries object" in msg
    log = random_log()
    path73 = save_mat(tmp_path / "o73.mat", simulink_tree(log), "7.3")
    with h5py.File(path73, "r+") as f:  # as MATLAB stores an MCOS object in v7.3
        ds = f.create_dataset("qlog", data=np.array([[0xDD000000, 2, 1, 1, 1, 1]], dtype=np.uint32))
        ds.attrs["MATLAB_class"] = np.bytes_("timeseries")
        ds.attrs["MATLAB_object_decode"] = np.int32(3)
    msg = _error(path73, {"q": {"source": "qlog"}})
    assert "variable 'qlog' is a MATLAB timeseries object" in msg


def test_bad_regex_ambiguous_and_csv_text(tmp_path, sl):
    _, tree = sl
    path = save_mat(tmp_path / "a.mat", tree)
    assert "'re:_pose$' matches 3 signals ('ref_pose', 'meas_pose', 'cm_pose')" in _error(
        path, {"q": {"source": "re:_pose$"}}
    )
    assert "bad regular expression" in _error(path, {"q": {"source": "re:("}})
    log = random_log()
    from lab_helpers import csv_columns

    p = save_csv(tmp_path / "a.csv", csv_columns(log))
    lines = p.read_text().splitlines()
    lines[7] = lines[7].replace(lines[7].split(",")[3], "oops", 1)
    p.write_text("\n".join(lines) + "\n")
    assert "CSV row 8, column 'ref_z': 'oops' is not a number" in _error(p, "csv_example")


def test_unsupported_file_type_and_not_found(tmp_path):
    p = tmp_path / "a.tdms"
    p.write_text("x")
    assert "unsupported file type '.tdms'" in _error(p, None)
    assert "file not found" in _error(tmp_path / "missing.mat", None)


# ------------------------------------------------------------------ the script: exit 2
def _script(monkeypatch, capsys, *args: str) -> tuple[int, str]:
    import runpy

    monkeypatch.setattr(sys, "argv", ["import_data.py", *args])
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_path(str(ROOT / "scripts" / "import_data.py"), run_name="__main__")
    return int(exit_info.value.code), capsys.readouterr().err.strip()


def test_script_bad_input_is_one_line(tmp_path, monkeypatch, capsys, sl):
    _, tree = sl
    tree["ref_pose"]["time"] = tree["ref_pose"]["time"][::-1].copy()
    path = save_mat(tmp_path / "a.mat", tree)
    code, err = _script(
        monkeypatch, capsys, f"in={path}", "mapping=simulink_example", f"hydra.run.dir={tmp_path}/h"
    )
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith(f"error: {path}: signal 'ref_pose' for ref (its time): time is not")
    assert "non-monotonic time" in err
    code, err = _script(
        monkeypatch, capsys, f"in={path}", "mapping=no_such_lab", f"hydra.run.dir={tmp_path}/h"
    )
    assert (
        code == 2
        and "mapping 'no_such_lab': no conf/data/{log,grid}_mapping/no_such_lab.yaml" in err
    )


@pytest.mark.parametrize(
    ("change", "expect"),
    [
        (lambda c: setattr(c.q, "scale", 0.0), "for q: scale must be a finite non-zero factor"),
        (lambda c: setattr(c.q, "scale", float("nan")), "for q: scale must be finite"),
        (lambda c: setattr(c.q, "scale", float("inf")), "for q: scale must be finite"),
        (lambda c: setattr(c.t, "scale", 0.0), "t: scale must be a finite non-zero factor"),
        (
            lambda c: setattr(c.f_fb, "columns", [1, 1, 2, 3, 4, 5]),
            "columns [1, 1, 2, 3, 4, 5] name column(s) [1] more than once",
        ),
        (lambda c: setattr(c, "max_gap_samples", 0.0), "max_gap_samples must be >= 1"),
        (
            lambda c: (setattr(c.q_cm, "source", None), setattr(c.q_cm, "default", float("nan"))),
            "q_cm: default must be finite",
        ),
    ],
)
def test_a_mapping_setting_that_cannot_be_used(tmp_path, sl, change, expect):
    """A scale of 0 / NaN / Inf, a column taken twice, a gap limit under one sample and a
    NaN default are one line naming the setting (were a ZeroDivisionError, a log of Inf,
    or silently accepted)."""
    from napas_gpt.data.lab.mapping import resolve_mapping

    _, tree = sl
    cfg = resolve_mapping("simulink_example", "log").config("log")
    change(cfg)
    assert expect in _error(save_mat(tmp_path / "a.mat", tree), cfg)


def test_clock_time_stamps_keep_their_rate(tmp_path):
    """Epoch-ms time stamps (1.7e12 ms): counted from the first one, a 2 kHz log is read at
    2000 Hz exactly with its steps intact (was 2000.14 Hz from float64-quantised steps), and
    the origin is kept in meta."""
    from lab_helpers import csv_columns

    log = random_log()
    cols = csv_columns(log)
    cols["time"] = 1.7e12 + np.round(cols["time"] * 2.0) / 2.0
    got, _ = read_log(save_csv(tmp_path / "a.csv", cols), "csv_example")
    assert got.sample_rate == log.sample_rate and got.t[0] == 0.0
    np.testing.assert_allclose(np.diff(got.t), 1.0 / log.sample_rate, rtol=1e-12)
    assert got.meta["time_origin_s"] == pytest.approx(1.7e9)


@pytest.mark.parametrize(
    ("change", "expect"),
    [
        (
            lambda t: t["meas_pose"]["signals"].update(
                values=[t["meas_pose"]["signals"]["values"]]
            ),
            "'meas_pose.signals.values' is in the file but is a cell of 1 element(s), not a numeric",
        ),
        (
            lambda t: t["meas_pose"].update(signals={}),
            "'meas_pose.signals' is in the file but is ",
        ),
        (lambda t: t.update(meas_pose="text"), "'meas_pose' is in the file but is text (char)"),
    ],
)
def test_a_signal_in_the_file_but_unreadable_says_what_it_is(tmp_path, sl, change, expect):
    """Not 'not found; the file has: ...' without the very variable the user sees."""
    _, tree = sl
    change(tree)
    msg = _error(save_mat(tmp_path / "a.mat", tree), "simulink_example")
    assert "signal 'meas_pose' for q: " + expect in msg, msg
