"""napas_gpt.data.lab.matfile: MATLAB v5/v7 files written by ``scipy.io.savemat`` (and, for
MATLAB objects, byte by byte as MATLAB writes them) become the tree of
:mod:`napas_gpt.data.lab.tree`: arrays exactly as ``scipy.io.loadmat`` reads them (MATLAB's
shape and class), structs as dicts in field order, struct and cell arrays as lists in MATLAB's
column-major order, char as str, what cannot be decoded as ObjectNode; v7.3 files are told
apart by their header and handed to h5py."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy
import scipy.io
import scipy.sparse
from mat_bytes import double, mcos, struct_, v5_file
from scipy.io.matlab import MatlabObject, MatlabOpaque

from napas_gpt.data.lab.matfile import V73_HEADER, _opaque_class, is_mat73, read_mat
from napas_gpt.data.lab.tree import LazyArray, ObjectNode
from napas_gpt.errors import NapasError

_SCIPY = tuple(int(p) for p in scipy.__version__.split(".")[:2])


def _loadmat(path) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = scipy.io.loadmat(str(path), squeeze_me=False, chars_as_strings=True)
    return {k: v for k, v in raw.items() if not k.startswith("__")}


# ------------------------------------------------------------------ tests
def _h5(path, userblock: int = 0, text: bytes | None = None):
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w", userblock_size=userblock) if userblock else h5py.File(path, "w") as f:
        ds = f.create_dataset("x", data=np.arange(6.0).reshape(2, 3))  # MATLAB's 3 x 2
        ds.attrs["MATLAB_class"] = np.bytes_("double")
    if text is not None:
        with open(path, "r+b") as fh:
            fh.write(text.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM")
    return path


@pytest.mark.parametrize(
    ("make", "v73"),
    [
        (lambda p: scipy.io.savemat(p, {"x": np.ones((2, 2))}) or p, False),
        (lambda p: scipy.io.savemat(p, {"x": np.ones((2, 2))}, do_compression=True) or p, False),
        (lambda p: _h5(p, 512, V73_HEADER + b", Platform: GLNXA64"), True),
        (lambda p: _h5(p, 512), True),  # HDF5 after an empty userblock
        (lambda p: _h5(p), True),  # plain HDF5, signature at byte 0
        (lambda p: p.write_bytes(V73_HEADER + b" but cut short") and p, True),  # the text alone
        (lambda p: p.write_bytes(b"MAT") and p, False),  # shorter than any header
    ],
    ids=["v5", "v7-compressed", "v73", "userblock-only", "plain-hdf5", "v73-text", "tiny"],
)
def test_is_mat73(tmp_path, make, v73):
    """v7.3 is MATLAB's text header or HDF5's signature at byte 512 or 0; scipy's v5/v7 are not."""
    assert is_mat73(make(tmp_path / "a.mat")) is v73


def test_arrays_are_what_loadmat_reads(tmp_path):
    """Every numeric variable is scipy.loadmat's own array: MATLAB's shape (a row vector stays
    1 x N, a 3-D array a x b x c) and class (int8, single, logical as uint8, complex)."""
    rng = np.random.default_rng(1)
    data = {
        "row": rng.normal(size=5),  # saved as 1 x 5 (oned_as='row')
        "col": rng.normal(size=(5, 1)),
        "mat": rng.normal(size=(4, 6)),
        "cube": rng.normal(size=(2, 3, 4)),
        "i8": np.array([[-3, 7]], dtype=np.int8),
        "u16": np.array([[65535]], dtype=np.uint16),
        "f32": rng.normal(size=(3, 2)).astype(np.float32),
        "flag": np.array([[True, False, True]]),
        "z": np.array([[1 + 2j, -3.5j]]),
    }
    for compressed in (False, True):
        path = tmp_path / f"a{compressed}.mat"
        scipy.io.savemat(path, data, do_compression=compressed)
        tree, reader, handle = read_mat(path)
        want = _loadmat(path)
        assert (reader, handle) == ("MATLAB v7", None)
        assert sorted(tree) == sorted(data)  # no __header__ / __version__ / __globals__
        for name, arr in want.items():
            got = tree[name]
            assert isinstance(got, np.ndarray) and got.dtype == arr.dtype, name
            assert got.shape == arr.shape, name
            np.testing.assert_array_equal(got, arr, err_msg=name)
        assert tree["row"].shape == (1, 5) and tree["cube"].shape == (2, 3, 4)
        np.testing.assert_array_equal(tree["cube"], data["cube"])


def test_structs_are_dicts_in_field_order(tmp_path):
    """A struct (Simulink's Structure With Time) is a dict with the file's field order (not
    sorted), nested structs nested, char fields as str, numbers as loadmat reads them."""
    t = np.arange(5.0)[:, None] / 2000.0
    values = np.random.default_rng(2).normal(size=(5, 3))
    sl = {
        "time": t,
        "signals": {"values": values, "dimensions": np.array([[3.0]]), "label": "q"},
        "blockName": "model/q",
    }
    order = {"zeta": 1.0, "alpha": np.array([[2.0, 3.0]]), "mid": "µm"}
    path = tmp_path / "s.mat"
    scipy.io.savemat(path, {"sl": sl, "order": order})
    tree, _, _ = read_mat(path)
    want = _loadmat(path)
    assert list(tree["order"]) == list(want["order"].dtype.names) == ["zeta", "alpha", "mid"]
    assert tree["order"]["mid"] == "µm"
    np.testing.assert_array_equal(tree["order"]["alpha"], [[2.0, 3.0]])
    assert list(tree["sl"]) == ["time", "signals", "blockName"]
    assert list(tree["sl"]["signals"]) == ["values", "dimensions", "label"]
    assert tree["sl"]["blockName"] == "model/q" and tree["sl"]["signals"]["label"] == "q"
    assert tree["sl"]["time"].tobytes() == t.tobytes()
    assert tree["sl"]["signals"]["values"].shape == (5, 3)
    np.testing.assert_array_equal(tree["sl"]["signals"]["values"], values)


def test_struct_and_cell_arrays_in_matlab_linear_order(tmp_path):
    """A 2 x 3 struct array and a 2 x 3 cell are lists in MATLAB's linear order (column-major:
    s(1,1), s(2,1), s(1,2), ...), as MATLAB's s(k) indexes them; a 1 x 1 struct is a dict."""
    s = np.empty((2, 3), dtype=[("v", object), ("name", object)])
    c = np.empty((2, 3), dtype=object)
    for i in range(2):
        for j in range(3):
            s[i, j]["v"] = np.array([[10.0 * (i + 1) + (j + 1)]])
            s[i, j]["name"] = f"s{i + 1}{j + 1}"
            c[i, j] = np.array([[10.0 * (i + 1) + (j + 1)]]) if j else f"c{i + 1}{j + 1}"
    one = np.empty((1, 1), dtype=[("v", object)])
    one[0, 0]["v"] = np.array([[4.0]])
    path = tmp_path / "a.mat"
    scipy.io.savemat(path, {"s": s, "c": c, "one": one})
    tree, _, _ = read_mat(path)
    linear = [(i, j) for j in range(3) for i in range(2)]  # MATLAB's k -> (row, column)
    assert [e["name"] for e in tree["s"]] == [f"s{i + 1}{j + 1}" for i, j in linear]
    assert [float(e["v"][0, 0]) for e in tree["s"]] == [10.0 * (i + 1) + (j + 1) for i, j in linear]
    assert tree["c"][:2] == ["c11", "c21"]
    assert [float(e[0, 0]) for e in tree["c"][2:]] == [12.0, 22.0, 13.0, 23.0]
    assert isinstance(tree["one"], dict) and tree["one"]["v"].tolist() == [[4.0]]


def test_char_arrays_are_text(tmp_path):
    """char is str: a row, non-ASCII, empty, a char matrix (rows joined by newlines) and a cell
    of strings (a list of str)."""
    path = tmp_path / "c.mat"
    cells = np.array(["first", "2nd"], dtype=object)
    scipy.io.savemat(
        path, {"t": "hello", "u": "µm", "e": "", "m": np.array(["ab", "cd"]), "cs": cells}
    )
    tree, _, _ = read_mat(path)
    assert tree == {"t": "hello", "u": "µm", "e": "", "m": "ab\ncd", "cs": ["first", "2nd"]}


def test_undecodable_values_are_object_nodes(tmp_path):
    """A sparse matrix, an old-style object inside a struct, and an MCOS object in a struct
    field (a Dataset in a results struct) are ObjectNodes with their class; the numbers beside
    them are still read."""
    rec = np.empty((1, 1), dtype=[("Time", object), ("Data", object)])
    rec[0, 0]["Time"] = np.zeros((3, 1))
    rec[0, 0]["Data"] = np.ones((3, 1))
    path = tmp_path / "o.mat"
    scipy.io.savemat(
        path,
        {
            "sp": scipy.sparse.csc_matrix(np.eye(3)),
            "res": {"ts": MatlabObject(rec, "timeseries"), "k": 2.0},
        },
    )
    tree, _, _ = read_mat(path)
    assert tree["sp"] == ObjectNode("sparse")
    assert tree["res"]["ts"] == ObjectNode("timeseries") and tree["res"]["k"].tolist() == [[2.0]]
    out = v5_file(
        tmp_path / "mcos.mat",
        struct_(
            "out",
            {
                "logsout": mcos("", "Simulink.SimulationData.Dataset"),
                "n": double("", [[1.0, 2.0]]),
            },
        ),
        double("tout", [[0.0], [0.5]]),
    )
    tree, reader, _ = read_mat(out)
    assert reader == "MATLAB v7" and sorted(tree) == ["out", "tout"]
    assert tree["out"]["logsout"] == ObjectNode("Simulink.SimulationData.Dataset")
    assert tree["out"]["n"].tolist() == [[1.0, 2.0]] and tree["tout"].tolist() == [[0.0], [0.5]]


def test_top_level_object_keeps_its_variable_name(tmp_path):
    """scipy files a top-level MCOS object under 'None': the tree has it by its own name."""
    path = v5_file(tmp_path / "ts.mat", double("t", [[0.0, 1.0]]), mcos("q_ts", "timeseries"))
    tree, _, _ = read_mat(path)
    assert sorted(tree) == ["q_ts", "t"]  # no 'None'
    assert tree["q_ts"] == ObjectNode("timeseries") and tree["t"].tolist() == [[0.0, 1.0]]


def test_every_top_level_object_is_kept(tmp_path):
    """Two timeseries variables (To Workspace blocks with Save format 'Timeseries') are both
    in the tree, so a mapping naming either gets the object's re-export message."""
    path = v5_file(
        tmp_path / "two.mat",
        mcos("q_ts", "timeseries"),
        double("t", [[0.0, 1.0]]),
        mcos("f_ts", "timeseries"),
    )
    tree, _, _ = read_mat(path)
    assert tree.get("q_ts") == ObjectNode("timeseries")
    assert tree.get("f_ts") == ObjectNode("timeseries")


def test_v73_file_goes_to_hdf5_and_stays_open(tmp_path):
    """A v7.3 file is read lazily through h5py: the handle stays open until closed, arrays are
    LazyArrays in MATLAB's shape."""
    path = _h5(tmp_path / "a.mat", 512, V73_HEADER + b", Platform: GLNXA64")
    tree, reader, handle = read_mat(path)
    try:
        assert reader == "MATLAB v7.3 (HDF5)" and handle.id.valid
        assert isinstance(tree["x"], LazyArray) and tree["x"].shape == (3, 2)
        np.testing.assert_array_equal(tree["x"].load(), np.arange(6.0).reshape(2, 3).T)
    finally:
        handle.close()


def test_v73_missed_by_the_header_check(tmp_path):
    """An HDF5 file behind a 1024-byte userblock whose text does not say 7.3 (scipy refuses it
    as version 2) still reaches the HDF5 reader."""
    path = _h5(tmp_path / "a.mat", 1024, b"MATLAB 5.0 MAT-file, renamed")
    assert not is_mat73(path)
    with pytest.raises(NotImplementedError):
        scipy.io.loadmat(str(path))  # the oracle: scipy reads version 2 from the header
    tree, reader, handle = read_mat(path)
    try:
        assert reader == "MATLAB v7.3 (HDF5)" and tree["x"].shape == (3, 2)
    finally:
        handle.close()


@pytest.mark.parametrize(
    ("content", "expect"),
    [
        (b"garbage" * 40, "cannot read MATLAB file (ValueError: "),
        (b"", "cannot read MATLAB file (MatReadError: "),
        (
            b"MATLAB 5.0 MAT-file".ljust(116) + b"\0" * 8 + b"\x00\x01IM" + b"\x0e\0\0\0\xff\0\0\0",
            "cannot read MATLAB file (",
        ),
    ],
    ids=["garbage", "empty", "truncated-variable"],
)
def test_unreadable_file_is_one_line(tmp_path, content, expect):
    """A file scipy cannot parse is one line naming the file and scipy's reason."""
    path = tmp_path / "bad.mat"
    path.write_bytes(content)
    with pytest.raises(NapasError) as err:
        read_mat(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: ") and expect in msg, msg


def test_an_object_with_other_field_names_keeps_its_class():
    """scipy 1.18 renames the opaque fields (``_TypeSystem``, ``_Class``, ...): the reader
    finds the class by the field's name, and with no such field reports an object."""
    fields = [("_TypeSystem", "O"), ("_Class", "O"), ("_ObjectMetadata", "O")]
    value = MatlabOpaque(np.array([(b"MCOS", b"timeseries", None)], dtype=fields))
    assert _opaque_class(value) == (None, "timeseries")
    odd = MatlabOpaque(np.array([(b"MCOS", None)], dtype=[("a", "O"), ("b", "O")]))
    assert _opaque_class(odd) == (None, "object")


def test_an_object_with_scipy_field_names_gives_its_variable_and_class():
    fields = [("s0", "O"), ("s1", "O"), ("s2", "O")]
    value = MatlabOpaque(np.array([(b"pos", b"MCOS", b"timeseries")], dtype=fields))
    assert _opaque_class(value) == ("pos", "timeseries")
