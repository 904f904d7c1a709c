"""napas_gpt.data.lab.writers: the files it writes, read back by independent readers.
v7 by ``scipy.io.loadmat`` (structs, struct arrays, cells, chars, MATLAB shapes and classes);
v7.3 by h5py (MATLAB's header, column-major datasets, ``MATLAB_class`` / ``MATLAB_fields`` /
``MATLAB_empty`` attributes, struct arrays and cells as references into ``#refs#``) and by
scipy's own version check; CSV by Python's ``csv`` module and ``float``, bit for bit."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import scipy.io
from scipy.io.matlab import matfile_version

from napas_gpt.data.lab.writers import (
    dspace_recorder,
    save_csv,
    save_mat,
    simulink_struct,
    simulink_struct_array,
)

RNG = np.random.default_rng(7)
T = 30


def _load(path) -> dict:
    return scipy.io.loadmat(str(path), squeeze_me=False, chars_as_strings=True)


def _text(cell) -> str:
    """A loadmat char value as str ('' for MATLAB's 0 x 0 char)."""
    return "".join(np.asarray(cell).reshape(-1).tolist())


# ------------------------------------------------------------------ layouts through v7
def test_simulink_struct_as_matlab_reads_it(tmp_path):
    """To Workspace's Structure With Time: time T x 1, signals.values T x k (a 1-D signal is
    T x 1), dimensions k, the label, title, plotStyle and blockName, values bit for bit."""
    t = np.arange(T) / 2000.0
    v = RNG.normal(size=(T, 4))
    path = save_mat(
        tmp_path / "s.mat",
        {"q": simulink_struct(t, v, "q", "model/q"), "one": simulink_struct(t, v[:, 0])},
    )
    assert matfile_version(str(path)) == (1, 0)  # MATLAB 5 format, read by MATLAB's load
    s = _load(path)["q"][0, 0]
    assert s.dtype.names == ("time", "signals", "blockName")
    sig = s["signals"][0, 0]
    assert sig.dtype.names == ("values", "dimensions", "label", "title", "plotStyle")
    assert s["time"].shape == (T, 1) and s["time"].tobytes() == t.tobytes()
    assert sig["values"].shape == (T, 4) and sig["values"].dtype == np.float64
    np.testing.assert_array_equal(sig["values"], v)
    assert sig["dimensions"].tolist() == [[4.0]] and sig["plotStyle"].tolist() == [[0.0, 0.0]]
    assert (_text(sig["label"]), _text(sig["title"]), _text(s["blockName"])) == ("q", "", "model/q")
    one = _load(path)["one"][0, 0]["signals"][0, 0]
    assert one["values"].shape == (T, 1) and one["dimensions"].tolist() == [[1.0]]
    assert one["values"][:, 0].tobytes() == v[:, 0].tobytes()


def test_simulink_struct_array_as_matlab_reads_it(tmp_path):
    """A Scope's signals(k): a 1 x k struct array on one time, in the order given."""
    t = np.arange(T) / 1000.0
    a, b = RNG.normal(size=(T, 3)), RNG.normal(size=T)
    path = save_mat(
        tmp_path / "s.mat", {"scope": simulink_struct_array(t, [("Ffb", a), ("", b)], "m/S")}
    )
    s = _load(path)["scope"][0, 0]
    sigs = s["signals"]
    assert sigs.shape == (1, 2)
    assert [_text(sigs[0, k]["label"]) for k in range(2)] == ["Ffb", ""]
    np.testing.assert_array_equal(sigs[0, 0]["values"], a)
    assert sigs[0, 1]["values"].shape == (T, 1) and sigs[0, 1]["dimensions"].tolist() == [[1.0]]
    assert s["time"][:, 0].tobytes() == t.tobytes() and _text(s["blockName"]) == "m/S"


def test_dspace_recorder_as_matlab_reads_it(tmp_path):
    """ControlDesk's recorder: X(i) per raster (Name, Data 1 x T, Unit 's', Raster), Y(k) per
    signal (Name, Data 1 x T, Unit if given, Raster), the Description."""
    t1, t2 = np.arange(T) / 2000.0, np.arange(T // 3) / 100.0
    q, cm = RNG.normal(size=T), RNG.normal(size=T // 3)
    rec = dspace_recorder(
        {"Host 2 kHz": t1, "Airmount": t2},
        [("Model Root/Sensors/q_x", q, "Host 2 kHz"), ("Model Root/cm_z", cm, "Airmount", "um")],
        "run 42",
    )
    r = _load(save_mat(tmp_path / "d.mat", {"run42": rec}))["run42"][0, 0]
    assert _text(r["Description"]) == "run 42"
    xs, ys = r["X"], r["Y"]
    assert xs.shape == (1, 2) and ys.shape == (1, 2)
    for x, name, t in ((xs[0, 0], "Host 2 kHz", t1), (xs[0, 1], "Airmount", t2)):
        assert (_text(x["Name"]), _text(x["Raster"]), _text(x["Unit"])) == (name, name, "s")
        assert x["Data"].shape == (1, t.size) and x["Data"][0].tobytes() == t.tobytes()
    for y, name, d, raster, unit in (
        (ys[0, 0], "Model Root/Sensors/q_x", q, "Host 2 kHz", ""),
        (ys[0, 1], "Model Root/cm_z", cm, "Airmount", "um"),
    ):
        assert (_text(y["Name"]), _text(y["Raster"]), _text(y["Unit"])) == (name, raster, unit)
        assert y["Data"].shape == (1, d.size) and y["Data"][0].tobytes() == d.tobytes()


def test_v7_tree_as_scipy_reads_it(tmp_path):
    """A tree's node types in v7: 1-D arrays are columns, dicts structs (nested, 40-character
    names kept), lists of dicts 1 x k struct arrays, other lists 1 x k cells, str char, the
    integer class kept; the path is returned and an existing file replaced."""
    long = "a_field_name_longer_than_thirty_one_chars"
    path = tmp_path / "t.mat"
    path.write_text("old")
    tree = {
        "v": np.arange(4.0),
        "m": RNG.normal(size=(3, 5)),
        "s": {"inner": {"deep": np.int16(-3)}, long: 2.5},
        "arr": [{"c": np.ones(2), "n": "a"}, {"c": np.zeros(3), "n": "b"}],
        "cell": [np.arange(3.0), "txt", 7.0],
        "txt": "héllo",
        long: 1.0,
    }
    assert save_mat(path, tree) == path
    m = _load(path)
    assert sorted(k for k in m if not k.startswith("__")) == sorted(tree)
    assert m["v"].shape == (4, 1) and m["v"][:, 0].tobytes() == tree["v"].tobytes()
    np.testing.assert_array_equal(m["m"], tree["m"])
    deep = m["s"][0, 0]["inner"][0, 0]["deep"]
    assert deep.dtype == np.int16 and deep.tolist() == [[-3]]
    assert m["s"][0, 0][long].tolist() == [[2.5]] and m[long].tolist() == [[1.0]]
    arr = m["arr"]
    assert arr.shape == (1, 2) and arr.dtype.names == ("c", "n")
    assert arr[0, 1]["c"].shape == (3, 1) and _text(arr[0, 1]["n"]) == "b"
    cell = m["cell"]
    assert cell.dtype == object and cell.shape == (1, 3)
    assert (
        cell[0, 0].shape == (3, 1) and _text(cell[0, 1]) == "txt" and cell[0, 2].tolist() == [[7.0]]
    )
    assert _text(m["txt"]) == "héllo"


def test_unknown_version_writes_nothing(tmp_path):
    """A version other than '7' / '7.3' is a ValueError, and neither the file nor a temporary
    one is left behind."""
    with pytest.raises(ValueError, match="version must be '7' or '7.3', got '6'"):
        save_mat(tmp_path / "a.mat", {"x": 1.0}, "6")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ v7.3 through h5py
def test_v73_header_is_matlabs(tmp_path):
    """The 128-byte MAT header in the 512-byte userblock: 116 bytes of text starting 'MATLAB
    7.3 MAT-file', subsystem offset, version 0x0200 and 'IM' (little-endian); scipy's own check
    reads version (2, 0), as it does for MATLAB's v7.3 files, and refuses it to h5py."""
    pytest.importorskip("h5py")
    path = save_mat(tmp_path / "a.mat", {"x": 1.0}, "7.3")
    head = path.read_bytes()[:512]
    assert head[:20] == b"MATLAB 7.3 MAT-file,"
    assert head[:116].rstrip(b" ").endswith(b"HDF5 schema 1.00 .") and head[115:116] == b" "
    assert head[116:124].strip(b" \0") == b""  # no subsystem data
    assert head[124:128] == b"\x00\x02IM" and head[128:] == b"\0" * 384
    assert matfile_version(str(path)) == (2, 0)
    with pytest.raises(NotImplementedError):
        scipy.io.loadmat(str(path))


def test_v73_arrays_are_column_major_with_their_class(tmp_path):
    """Each array is stored transposed (h5py sees MATLAB's dimensions reversed: a 1-D array is
    MATLAB's N x 1, a 2 x 3 x 4 array 4 x 3 x 2) with its MATLAB_class; logical is uint8
    with MATLAB_int_decode 1; empty arrays and '' hold their dimensions under MATLAB_empty;
    text is UTF-16 code units, N x 1 on disk."""
    h5py = pytest.importorskip("h5py")
    arrays = {
        "d": (RNG.normal(size=(5, 2)), "double"),
        "cube": (RNG.normal(size=(2, 3, 4)), "double"),
        "vec": (np.arange(6.0), "double"),
        "s": (np.float32(1.5), "single"),
        "i8": (np.array([[-1, 2]], dtype=np.int8), "int8"),
        "u16": (np.array([[65535]], dtype=np.uint16), "uint16"),
        "i64": (np.array([[2**40]], dtype=np.int64), "int64"),
        "b": (np.array([[True, False, True]]), "logical"),
    }
    tree = {k: a for k, (a, _) in arrays.items()}
    tree.update(empty=np.zeros((0, 3)), blank="", txt="µm q")
    path = save_mat(tmp_path / "a.mat", tree, "7.3")
    with h5py.File(path, "r") as f:
        assert f.userblock_size == 512
        for name, (a, cls) in arrays.items():
            ds = f[name]
            matlab = np.asarray(a).reshape(-1, 1) if np.ndim(a) == 1 else np.atleast_2d(a)
            assert ds.attrs["MATLAB_class"] == cls.encode(), name
            assert ds.shape == matlab.shape[::-1], name
            want = matlab.astype(np.uint8) if cls == "logical" else matlab
            assert ds.dtype == want.dtype, name
            np.testing.assert_array_equal(ds[()], want.T, err_msg=name)
        assert f["b"].attrs["MATLAB_int_decode"] == 1
        assert f["vec"].shape == (1, 6)  # MATLAB's 6 x 1 column
        e = f["empty"]
        assert e.attrs["MATLAB_empty"] == 1 and e.attrs["MATLAB_class"] == b"double"
        assert e[()].dtype == np.uint64 and e[()].tolist() == [0, 3]
        blank = f["blank"]
        assert blank.attrs["MATLAB_empty"] == 1 and blank.attrs["MATLAB_class"] == b"char"
        txt = f["txt"]
        assert txt.shape == (4, 1) and txt.dtype == np.uint16
        assert txt.attrs["MATLAB_class"] == b"char" and txt.attrs["MATLAB_int_decode"] == 2
        assert "".join(map(chr, txt[()][:, 0])) == "µm q"


def _fields(group) -> list[str]:
    return [b"".join(np.asarray(n).tolist()).decode() for n in group.attrs["MATLAB_fields"]]


def test_v73_structs_struct_arrays_and_cells(tmp_path):
    """A struct is a group with MATLAB_class 'struct' and MATLAB_fields in the dict's order; a
    1 x k struct array stores each field as a k-long reference dataset without a class, each
    reference to its element in '#refs#'; a cell is a reference dataset of class 'cell'."""
    h5py = pytest.importorskip("h5py")
    a0, a1 = RNG.normal(size=(4, 2)), RNG.normal(size=(3, 1))
    tree = {
        "s": {"zeta": 1.0, "alpha": {"deep": np.arange(3.0)}},
        "arr": [{"v": a0, "n": "first"}, {"v": a1, "n": "second"}],
        "c": [a0, "x", 2.0],
    }
    path = save_mat(tmp_path / "a.mat", tree, "7.3")
    with h5py.File(path, "r") as f:
        s = f["s"]
        assert isinstance(s, h5py.Group) and s.attrs["MATLAB_class"] == b"struct"
        assert _fields(s) == ["zeta", "alpha"] and _fields(s["alpha"]) == ["deep"]
        assert s["alpha/deep"][()].tolist() == [[0.0, 1.0, 2.0]]
        arr = f["arr"]
        assert arr.attrs["MATLAB_class"] == b"struct" and _fields(arr) == ["v", "n"]
        for field in ("v", "n"):
            ds = arr[field]
            assert ds.shape == (2, 1) and "MATLAB_class" not in ds.attrs
            assert h5py.check_dtype(ref=ds.dtype) is not None
        for k, (v, n) in enumerate(((a0, "first"), (a1, "second"))):
            elem = f[arr["v"][k, 0]]
            assert elem.name.startswith("/#refs#/") and elem.attrs["MATLAB_class"] == b"double"
            np.testing.assert_array_equal(elem[()], v.T)
            assert "".join(map(chr, f[arr["n"][k, 0]][()][:, 0])) == n
        c = f["c"]
        assert c.attrs["MATLAB_class"] == b"cell" and c.shape == (3, 1)
        np.testing.assert_array_equal(f[c[0, 0]][()], a0.T)
        assert "".join(map(chr, f[c[1, 0]][()][:, 0])) == "x" and f[c[2, 0]][()].tolist() == [[2.0]]
        names = [f[r].name for r in (*arr["v"][:, 0], *arr["n"][:, 0], *c[:, 0])]
        assert len(set(names)) == len(names)  # every element its own dataset


def test_struct_array_fields_are_every_elements(tmp_path):
    """A field only a later element has is still a field of the struct array (MATLAB gives
    every element every field): ``[]`` where an element lacks it, in v7 and v7.3."""
    h5py = pytest.importorskip("h5py")
    tree = {"arr": [{"a": 1.0}, {"a": 2.0, "late": np.arange(3.0)}]}
    m = _load(save_mat(tmp_path / "v7.mat", tree))
    arr = m["arr"]
    assert arr.dtype.names == ("a", "late")
    assert arr[0, 0]["late"].size == 0 and arr[0, 1]["late"][:, 0].tolist() == [0.0, 1.0, 2.0]
    with h5py.File(save_mat(tmp_path / "v73.mat", tree, "7.3"), "r") as f:
        g = f["arr"]
        assert _fields(g) == ["a", "late"]
        first, second = (f[g["late"][k, 0]] for k in range(2))
        assert first.attrs["MATLAB_empty"] == 1 and second[()].tolist() == [[0.0, 1.0, 2.0]]


def test_v73_refuses_a_complex_array_by_name(tmp_path):
    """A dtype the v7.3 writer has no MATLAB class for is a one-line ValueError naming the
    variable, not a KeyError, and leaves no file."""
    pytest.importorskip("h5py")
    with pytest.raises(ValueError, match=r"^z: a complex128 array cannot be written"):
        save_mat(tmp_path / "c.mat", {"z": np.ones(3) * 1j}, "7.3")
    assert list(tmp_path.iterdir()) == []


def test_v7_and_v73_agree_on_matlab_shapes(tmp_path):
    """The same tree has the same MATLAB shapes and values in both versions: loadmat's shape
    is h5py's reversed."""
    h5py = pytest.importorskip("h5py")
    tree = {
        "col": np.arange(5.0),
        "mat": RNG.normal(size=(3, 4)),
        "cube": RNG.normal(size=(2, 3, 4)),
        "scalar": 2.0,
    }
    v7 = _load(save_mat(tmp_path / "a.mat", tree))
    with h5py.File(save_mat(tmp_path / "b.mat", tree, "7.3"), "r") as f:
        for name in tree:
            assert v7[name].shape == f[name].shape[::-1], name
            np.testing.assert_array_equal(v7[name], f[name][()].T, err_msg=name)


# ------------------------------------------------------------------ CSV
@pytest.mark.parametrize("delimiter", [",", ";", "\t"])
def test_csv_as_python_csv_reads_it(tmp_path, delimiter):
    """One header row of the names in order, then one row per sample; float() of each cell is
    the value bit for bit (tiny, huge, negative zero, NaN and infinities included); (T, 1)
    columns are accepted; the file ends with a newline."""
    n = 12
    cols = {
        "time": np.arange(n) / 2000.0,
        "q_x [mm]": RNG.normal(size=n) * 10.0 ** RNG.integers(-300, 300, size=n),
        "Fz (N)": RNG.normal(size=(n, 1)),
    }
    cols["q_x [mm]"][:5] = [-0.0, 5e-324, math.nan, math.inf, -math.inf]
    path = save_csv(tmp_path / "a.csv", cols, delimiter=delimiter)
    text = path.read_text()
    assert text.endswith("\n") and not text.endswith("\n\n")
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh, delimiter=delimiter))
    assert rows[0] == list(cols) and len(rows) == n + 1
    got = np.array([[float(c) for c in r] for r in rows[1:]])
    want = np.column_stack([np.ravel(v) for v in cols.values()])
    assert got.tobytes() == want.tobytes()  # NaN's and -0.0's bits too


def test_csv_columns_of_different_lengths_write_nothing(tmp_path):
    """Columns must have one length; a mismatch leaves no file."""
    with pytest.raises(ValueError):
        save_csv(tmp_path / "a.csv", {"a": np.ones(3), "b": np.ones(4)})
    assert list(tmp_path.iterdir()) == []


def test_csv_header_names_are_quoted_when_needed(tmp_path):
    """A name with the delimiter in it ('F [N, m]') comes back as one column."""
    path = save_csv(tmp_path / "a.csv", {"t": np.arange(2.0), "F [N, m]": np.ones(2)})
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "F [N, m]"] and all(len(r) == 2 for r in rows)
