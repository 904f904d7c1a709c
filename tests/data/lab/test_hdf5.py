"""napas_gpt.data.lab.hdf5: MATLAB v7.3 files written here with plain h5py in MATLAB's own
layout (column-major datasets, so h5py sees every dimension reversed; ``MATLAB_class``,
``MATLAB_fields``, ``MATLAB_empty`` attributes; struct arrays and cells as references into
``#refs#``) come back as the tree a v7 file gives: arrays in MATLAB's shape, exactly, read only
when used; structs in field order; struct and cell arrays in MATLAB's linear order."""

from __future__ import annotations

import numpy as np
import pytest

from napas_gpt.data.lab.hdf5 import read_mat73
from napas_gpt.data.lab.tree import LazyArray, ObjectNode
from napas_gpt.errors import NapasError

h5py = pytest.importorskip("h5py")

HEADER = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 ."


# ------------------------------------------------------------------ MATLAB's layout, by hand
def _cls(obj, name: str):
    obj.attrs["MATLAB_class"] = np.bytes_(name)
    return obj


def _array(parent, name: str, a, cls: str = "double"):
    """A MATLAB array ``a`` (MATLAB's shape) stored column-major: h5py shape reversed."""
    return _cls(parent.create_dataset(name, data=np.asarray(a).T), cls)


def _char(parent, name: str, text: str):
    """A 1 x N char: UTF-16 code units, N x 1 on disk."""
    codes = np.array([[ord(c)] for c in text], dtype=np.uint16)
    ds = _cls(parent.create_dataset(name, data=codes), "char")
    ds.attrs["MATLAB_int_decode"] = np.int32(2)
    return ds


def _fields(group, names: list[str]) -> None:
    """MATLAB_fields: a variable-length array of single characters per field name."""
    value = np.empty(len(names), dtype=object)
    for i, n in enumerate(names):
        value[i] = np.frombuffer(n.encode(), dtype="S1")
    group.attrs.create("MATLAB_fields", value, dtype=h5py.vlen_dtype(np.dtype("S1")))


def _empty(parent, name: str, dims, cls: str):
    ds = _cls(parent.create_dataset(name, data=np.array(dims, dtype=np.uint64)), cls)
    ds.attrs["MATLAB_empty"] = np.uint8(1)
    return ds


def _file(path, build):
    with h5py.File(path, "w", userblock_size=512) as f:
        build(f, f.create_group("#refs#"))
    with open(path, "r+b") as fh:
        fh.write(HEADER.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM")
    return path


def _read(path):
    tree, handle = read_mat73(path)
    return tree, handle


# ------------------------------------------------------------------ tests
def test_numeric_arrays_come_back_in_matlab_shape(tmp_path):
    """Each array's shape is MATLAB's (h5py's reversed) before it is read, and load() gives the
    MATLAB array bit for bit in its stored class; a T x 6 log stays T x 6."""
    rng = np.random.default_rng(0)
    arrays = {
        "log": (rng.normal(size=(40, 6)), "double"),
        "col": (rng.normal(size=(7, 1)), "double"),
        "row": (rng.normal(size=(1, 7)), "double"),
        "cube": (rng.normal(size=(2, 3, 4)), "double"),
        "f32": (rng.normal(size=(3, 2)).astype(np.float32), "single"),
        "i32": (rng.integers(-9, 9, size=(2, 5)).astype(np.int32), "int32"),
        "u64": (np.array([[2**63 + 1]], dtype=np.uint64), "uint64"),
        "flag": (np.array([[1, 0, 1]], dtype=np.uint8), "logical"),
        "raw": (rng.normal(size=(3, 2)), None),  # no MATLAB_class: still MATLAB's layout
    }

    def build(f, refs):
        for name, (a, cls) in arrays.items():
            if cls is None:
                f.create_dataset(name, data=a.T)
            else:
                _array(f, name, a, cls)

    tree, handle = _read(_file(tmp_path / "a.mat", build))
    try:
        assert sorted(tree) == sorted(arrays)  # '#refs#' is not a variable
        for name, (a, _) in arrays.items():
            node = tree[name]
            assert isinstance(node, LazyArray) and node.shape == a.shape, name
            got = node.load()
            assert got.shape == a.shape and got.dtype == a.dtype, name
            assert got.tobytes() == np.ascontiguousarray(a).tobytes(), name
        assert handle.id.valid  # open: the arrays are read from it when used
    finally:
        handle.close()
    with pytest.raises((RuntimeError, OSError)):  # not cached: read from the (closed) file
        tree["log"].load()


def test_complex_array(tmp_path):
    """A complex array (a compound of 'real' and 'imag') is complex, in MATLAB's shape."""
    z = np.array([[1 + 2j, 3 - 4j, -5j]])  # 1 x 3
    comp = np.empty(z.T.shape, dtype=[("real", "<f8"), ("imag", "<f8")])
    comp["real"], comp["imag"] = z.T.real, z.T.imag
    tree, handle = _read(
        _file(tmp_path / "z.mat", lambda f, r: _cls(f.create_dataset("z", data=comp), "double"))
    )
    try:
        assert tree["z"].shape == (1, 3)
        np.testing.assert_array_equal(tree["z"].load(), z)
    finally:
        handle.close()


def test_char_is_text(tmp_path):
    """char (uint16 code units, transposed) is str: ASCII, non-ASCII, a 2 x 3 char matrix (its
    rows joined by a newline) and a 1-D code dataset."""

    def build(f, refs):
        _char(f, "label", "q_x")
        _char(f, "unit", "µm")
        codes = np.array([[ord(a), ord(b)] for a, b in zip("abc", "xyz")], dtype=np.uint16)
        _cls(f.create_dataset("rows", data=codes), "char")  # MATLAB ['abc'; 'xyz'], 3 x 2 here
        _cls(
            f.create_dataset("flat", data=np.array([ord(c) for c in "hi"], dtype=np.uint16)), "char"
        )

    tree, handle = _read(_file(tmp_path / "c.mat", build))
    handle.close()
    assert tree == {"label": "q_x", "unit": "µm", "rows": "abc\nxyz", "flat": "hi"}


def test_struct_fields_in_matlab_fields_order(tmp_path):
    """A struct's fields follow MATLAB_fields (h5py lists them alphabetically); a field the list
    lacks comes after, a listed name the group lacks is skipped; structs nest."""

    def build(f, refs):
        sl = _cls(f.create_group("sl"), "struct")
        _fields(sl, ["time", "signals", "blockName", "gone"])
        _array(sl, "time", np.arange(4.0)[:, None])
        sig = _cls(sl.create_group("signals"), "struct")
        _fields(sig, ["values", "label"])
        _array(sig, "values", np.arange(8.0).reshape(4, 2))
        _char(sig, "label", "q")
        _char(sl, "blockName", "model/q")
        _array(sl, "extra", np.array([[1.0]]))  # not in MATLAB_fields
        plain = _cls(f.create_group("plain"), "struct")  # no MATLAB_fields at all
        _array(plain, "b", np.array([[2.0]]))
        _array(plain, "a", np.array([[1.0]]))

    tree, handle = _read(_file(tmp_path / "s.mat", build))
    try:
        assert list(tree["sl"]) == ["time", "signals", "blockName", "extra"]
        assert list(tree["sl"]["signals"]) == ["values", "label"]
        assert tree["sl"]["signals"]["label"] == "q" and tree["sl"]["blockName"] == "model/q"
        np.testing.assert_array_equal(
            tree["sl"]["signals"]["values"].load(), np.arange(8.0).reshape(4, 2)
        )
        assert tree["sl"]["time"].shape == (4, 1)
        assert list(tree["plain"]) == ["a", "b"]  # h5py's order when MATLAB gives none
    finally:
        handle.close()


def test_struct_array_and_cell_in_matlab_linear_order(tmp_path):
    """A 2 x 3 struct array (a reference dataset per field, reversed to 3 x 2) and a 2 x 3 cell
    are lists in MATLAB's linear order s(1,1), s(2,1), s(1,2), ...; elements decode fully."""
    linear = [(i, j) for j in range(3) for i in range(2)]

    def build(f, refs):
        s = _cls(f.create_group("s"), "struct")
        _fields(s, ["v", "name"])
        v = np.empty((3, 2), dtype=h5py.ref_dtype)  # h5py's view of MATLAB's 2 x 3
        name = np.empty((3, 2), dtype=h5py.ref_dtype)
        c = np.empty((3, 2), dtype=h5py.ref_dtype)
        for i, j in linear:
            v[j, i] = _array(refs, f"v{i}{j}", [[10.0 * (i + 1) + (j + 1)]]).ref
            name[j, i] = _char(refs, f"n{i}{j}", f"s{i + 1}{j + 1}").ref
            c[j, i] = _char(refs, f"c{i}{j}", f"c{i + 1}{j + 1}").ref
        s.create_dataset("v", data=v)
        s.create_dataset("name", data=name)
        _cls(f.create_dataset("c", data=c), "cell")
        f.create_dataset("bare", data=c[:1])  # references without a class: a cell too

    tree, handle = _read(_file(tmp_path / "a.mat", build))
    try:
        assert [e["name"] for e in tree["s"]] == [f"s{i + 1}{j + 1}" for i, j in linear]
        assert [float(e["v"].load()[0, 0]) for e in tree["s"]] == [
            10.0 * (i + 1) + (j + 1) for i, j in linear
        ]
        assert list(tree["s"][0]) == ["v", "name"]
        assert tree["c"] == [f"c{i + 1}{j + 1}" for i, j in linear]
        assert tree["bare"] == ["c11", "c21"]
    finally:
        handle.close()


@pytest.mark.parametrize(
    "attr",
    [np.bytes_("char"), "char", np.array([b"c", b"h", b"a", b"r"])],
    ids=["bytes", "str", "char-array"],
)
def test_class_attribute_in_each_string_form(tmp_path, attr):
    """MATLAB_class as fixed-length bytes (MATLAB's), a variable-length str, or an array of
    single characters all name the class."""

    def build(f, refs):
        ds = f.create_dataset("t", data=np.array([[ord(c)] for c in "ok"], dtype=np.uint16))
        ds.attrs["MATLAB_class"] = attr

    tree, handle = _read(_file(tmp_path / "a.mat", build))
    handle.close()
    assert tree["t"] == "ok"


def test_empty_values(tmp_path):
    """MATLAB_empty datasets hold dimensions, not data: '' for char, [] for a cell, {} for a
    struct, a 2-D array with no elements for numbers (also when no dimensions are stored)."""

    def build(f, refs):
        _empty(f, "text", [1, 0], "char")
        _empty(f, "cell", [0, 0], "cell")
        _empty(f, "st", [0, 0], "struct")
        _empty(f, "num", [0, 3], "double")
        _empty(f, "scalar_dims", [0], "double")

    tree, handle = _read(_file(tmp_path / "e.mat", build))
    handle.close()
    assert (tree["text"], tree["cell"], tree["st"]) == ("", [], {})
    assert isinstance(tree["num"], np.ndarray) and tree["num"].size == 0
    assert sorted(tree["num"].shape) == [0, 3]
    assert tree["scalar_dims"].shape == (0, 0)


def test_undecodable_values_are_object_nodes(tmp_path):
    """What MATLAB alone can decode is an ObjectNode with its class: a sparse matrix (a group
    with MATLAB_sparse), a function handle / table group, an MCOS object (MATLAB_object_decode),
    a class no reader knows, a variable-length string; '#subsystem#' is no variable."""

    def build(f, refs):
        sp = _cls(f.create_group("sp"), "double")
        sp.attrs["MATLAB_sparse"] = np.uint64(3)
        _array(sp, "data", np.array([1.0, 2.0, 3.0]))
        _cls(f.create_group("fh"), "function_handle")
        _cls(f.create_group("tbl"), "table")
        ts = _array(f, "ts", np.array([[0xDD000000, 2, 1, 1, 1, 1]], dtype=np.uint32), "timeseries")
        ts.attrs["MATLAB_object_decode"] = np.int32(3)
        _array(f, "odd", np.array([[1.0]]), "half")
        f.create_dataset("vs", data=np.array(["a", "bc"], dtype=h5py.string_dtype()))
        f.create_group("#subsystem#")

    tree, handle = _read(_file(tmp_path / "o.mat", build))
    handle.close()
    assert tree == {
        "fh": ObjectNode("function_handle"),
        "odd": ObjectNode("half"),
        "sp": ObjectNode("sparse"),
        "tbl": ObjectNode("table"),
        "ts": ObjectNode("timeseries"),
        "vs": ObjectNode("object"),
    }


def test_file_that_is_not_hdf5_is_one_line(tmp_path):
    """A .mat that h5py cannot open is one line naming the file."""
    path = tmp_path / "bad.mat"
    path.write_bytes(HEADER.ljust(128, b" ") + b"not hdf5" * 100)
    with pytest.raises(NapasError) as err:
        read_mat73(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: cannot open MATLAB v7.3 (HDF5) file ("), msg
