"""napas_gpt.data.lab.importer: a canonical log / grid written in each lab layout comes back
as the same canonical arrays (exactly, or to 1e-12 after a unit conversion)."""

from __future__ import annotations

import numpy as np
import pytest
from lab_helpers import (
    AXES,
    CM,
    LAYOUTS,
    assert_same_grid,
    assert_same_log,
    dspace_tree,
    lab_grid_tree,
    mm_mrad,
    random_grid,
    random_log,
    simulink_tree,
    write_layout,
)

from napas_gpt.data import lab
from napas_gpt.data.dataset import save_dataset
from napas_gpt.data.lab import read_grid, read_log
from napas_gpt.data.lab.writers import (
    save_csv,
    save_mat,
    simulink_struct_array,
)
from napas_gpt.data.log import load_log, save_log


@pytest.mark.parametrize("layout", LAYOUTS)
def test_log_layout_round_trips(tmp_path, layout):
    log = random_log()
    path, mapping = write_layout(log, layout, tmp_path)
    got, report = read_log(path, mapping)
    assert_same_log(got, log, exact=True)
    assert report.resampled == [] and report.defaulted == []
    if (
        layout != "csv"
    ):  # CSV has no meta variable (a mapping's meta: gives it, see test_import_scripts)
        assert got.meta["controller"] == log.meta["controller"]
    assert got.meta["import"]["mapping"].startswith(f"mapping '{mapping}'")
    assert lab.load_log(path, mapping=mapping).q.tobytes() == got.q.tobytes()


@pytest.mark.parametrize("layout", ["simulink", "simulink_v73", "dspace", "csv"])
def test_unit_conversion_of_any_values_to_1e_12(tmp_path, layout):
    log = random_log(exact=False)
    path, mapping = write_layout(log, layout, tmp_path)
    got, _ = read_log(path, mapping)
    assert_same_log(got, log)
    assert not np.array_equal(got.q, log.q)  # mm -> m is not exact in general


def test_readers_and_layouts_are_named(tmp_path):
    log = random_log()
    seen = {}
    for layout in LAYOUTS:
        path, mapping = write_layout(log, layout, tmp_path)
        _, report = read_log(path, mapping)
        seen[layout] = (report.reader, report.layouts)
    assert seen["flat_npz"] == ("flat .npz", ["array"])
    assert seen["flat_mat"][0] == "MATLAB v7"
    assert seen["simulink"] == ("MATLAB v7", ["Simulink Structure With Time"])
    assert seen["simulink_v73"] == ("MATLAB v7.3 (HDF5)", ["Simulink Structure With Time"])
    assert seen["simulink_array"] == ("MATLAB v7", ["array"])
    assert seen["dspace_v73"] == ("MATLAB v7.3 (HDF5)", ["dSPACE ControlDesk recorder"])
    assert seen["csv"][0].startswith("CSV")


def test_canonical_file_without_mapping_is_unchanged(tmp_path):
    log = random_log()
    path = save_log(log, tmp_path / "c.npz")
    plain = load_log(path)
    mapped = lab.load_log(path, mapping="canonical")
    assert_same_log(mapped, plain, exact=True)
    assert "import" not in plain.meta  # the old path: nothing added


def test_v73_file_is_matlab_layout(tmp_path):
    """The test writer's v7.3 file is what MATLAB writes: header, transposed datasets, classes."""
    import h5py

    log = random_log(n=50)
    path = save_mat(tmp_path / "a.mat", simulink_tree(log), "7.3")
    head = path.read_bytes()[:128]
    assert head.startswith(b"MATLAB 7.3 MAT-file") and head[126:128] == b"IM"
    with h5py.File(path, "r") as f:
        assert f.userblock_size == 512
        values = f["meas_pose/signals/values"]
        assert values.shape == (6, 50)  # h5py sees MATLAB's 50 x 6 transposed
        assert values.attrs["MATLAB_class"] == b"double"
        assert f["meas_pose"].attrs["MATLAB_class"] == b"struct"
        label = f["meas_pose/signals/label"]
        assert label.attrs["MATLAB_class"] == b"char" and label.dtype == np.uint16
        assert "".join(map(chr, label[()].reshape(-1))) == "q"


def test_simulink_struct_array_of_signals(tmp_path):
    """Several signals in one struct array (a Scope's Structure With Time), found by label."""
    log = random_log()
    tree = simulink_tree(log)
    del tree["ctrl_wrench"]
    tree["scope"] = simulink_struct_array(log.t, [("Ffb", log.f_fb), ("Fff", log.f_ff)])
    mapping = {
        **_simulink_mapping(),
        "f_fb": {"source": "scope.Ffb"},
        "f_ff": {"source": "Fff"},  # the label alone
    }
    for version in ("7", "7.3"):
        path = save_mat(tmp_path / f"scope{version}.mat", tree, version)
        got, _ = read_log(path, mapping)
        assert_same_log(got, log)


def _simulink_mapping() -> dict:
    return {
        "t": {"source": None},
        "ref": {"source": "ref_pose", "unit": ["mm", "mrad"]},
        "q": {
            "source": "meas_pose",
            "unit": ["mm", "mrad"],
            "axes": ["y", "x", "z", "rz", "ry", "rx"],
        },
        "q_cm": {"source": "cm_pose", "unit": ["um", "urad"]},
    }


def test_simulink_matrix_signal_time_last(tmp_path):
    """A Simulink matrix signal (dimensions [6 1]) saves values as 6 x 1 x T."""
    log = random_log()
    tree = simulink_tree(log)
    tree["ref_pose"]["signals"]["values"] = mm_mrad(log.ref).T[:, None, :]
    tree["ref_pose"]["signals"]["dimensions"] = np.array([[6.0, 1.0]])
    got, _ = read_log(save_mat(tmp_path / "m.mat", tree), "simulink_example")
    assert_same_log(got, log)


def test_dspace_names_and_rasters(tmp_path):
    """Full model paths and regular expressions find signals; Y(k).XIndex links a raster."""
    log = random_log()
    tree = dspace_tree(log)
    for y in tree["run42"]["Y"]:
        y["XIndex"] = np.array([[2.0 if "Airmount" in y["Name"] else 1.0]])
        y["Raster"] = ""  # no raster names: XIndex decides
    mapping = {
        "ref": {
            "source": [f"Model Root/Setpoint/ref_{a}" for a in AXES],
            "unit": ["mm", "mrad"],
        },
        "q": {"source": [f"re:Sensors/q_{a}$" for a in AXES], "unit": ["mm", "mrad"]},
        "q_cm": {"source": [f"cm_{a}" for a in CM], "unit": ["um", "urad"]},
        "f_fb": {"source": [f"run42.Y({k})" for k in range(19, 25)]},
        "f_ff": {"source": [f"Feedforward/{a}" for a in ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")]},
        "t": {"source": "Host 2 kHz"},  # an X raster by name
    }
    got, _ = read_log(save_mat(tmp_path / "d.mat", tree), mapping)
    assert_same_log(got, log)


@pytest.mark.parametrize("version", ["7", "7.3"])
def test_grid_layout_round_trips(tmp_path, version):
    ds = random_grid()
    path = save_mat(tmp_path / f"g{version}.mat", lab_grid_tree(ds), version)
    got, report = read_grid(path, "lab_example")
    assert_same_grid(got, ds)
    assert got.meta["source"] == "test" and report.defaulted == []
    assert lab.load_dataset(path, mapping="lab_example").sha256() == got.sha256()


def test_grid_canonical_and_csv(tmp_path):
    ds = random_grid()
    flat = save_dataset(ds, tmp_path / "g.npz")
    got, _ = read_grid(flat)
    np.testing.assert_array_equal(got.w, ds.w)
    assert got.sha256() == ds.sha256()
    cols = {f"w{j + 1}": ds.w[:, j] for j in range(8)}
    cols.update({"Fz [N]": ds.fz, "Fz_ff [N]": ds.fz_ff, "rep": ds.experiment})
    path = save_csv(tmp_path / "g.csv", cols)
    mapping = {
        "w": {"source": [f"w{j + 1}" for j in range(8)]},
        "fz": {"source": "Fz"},  # the header's unit suffix is not part of the name
        "fz_ff": {"source": "Fz_ff [N]"},
        "experiment": {"source": "rep"},
    }
    got, _ = read_grid(path, mapping)
    assert got.sha256() == ds.sha256()  # %.17g text is exact
