"""napas_gpt.data.lab.source: the signal index of a lab's file. Files written by
``scipy.io.savemat`` (structs as dicts, struct arrays as numpy record arrays), by plain h5py
(v7.3) and by ``numpy.savez`` / text are opened by the reader their suffix and header call for;
each signal is found by every name the module documents (variable, struct path, Simulink
label, dSPACE model path and its trailing parts, ``re:``) with its own time vector, and loads
as samples x columns float64 equal to what was written. Ambiguous names, MATLAB objects and
bad shapes are one-line NapasErrors naming the file and the signal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.sparse

from napas_gpt.data.lab.source import (
    ARRAY,
    DSPACE,
    SIMULINK,
    Signal,
    SourceFile,
    object_message,
    open_source,
)
from napas_gpt.data.lab.tree import ObjectNode
from napas_gpt.errors import NapasError

RNG = np.random.default_rng(3)
T = 50
TIME = np.arange(T)[:, None] / 2000.0


def _records(entries: list[dict]) -> np.ndarray:
    """A 1 x k MATLAB struct array for scipy.io.savemat."""
    names = list(entries[0])
    arr = np.empty((1, len(entries)), dtype=[(n, object) for n in names])
    for k, e in enumerate(entries):
        for n in names:
            arr[0, k][n] = e[n]
    return arr


def _error(call, *args) -> str:
    with pytest.raises(NapasError) as err:
        call(*args)
    msg = str(err.value)
    assert "\n" not in msg, msg
    return msg


# ------------------------------------------------------------------ Simulink
@pytest.fixture
def simulink_file(tmp_path):
    """A To Workspace struct (one signal, label 'q') and a Scope's struct array of two signals
    ('Ffb' and an unlabelled one) on one time, as MATLAB saves them (scipy.io.savemat)."""
    q, ffb, other = RNG.normal(size=(T, 6)), RNG.normal(size=(T, 3)), RNG.normal(size=(T, 1))
    sig = {"values": q, "dimensions": np.array([[6.0]]), "label": "q"}
    scope = _records(
        [
            {"values": ffb, "dimensions": np.array([[3.0]]), "label": "Ffb"},
            {"values": other, "dimensions": np.array([[1.0]]), "label": ""},
        ]
    )
    path = tmp_path / "sl.mat"
    scipy.io.savemat(
        path,
        {
            "meas": {"time": TIME, "signals": sig, "blockName": "model/q"},
            "scope": {"time": TIME, "signals": scope, "blockName": "model/Scope"},
            "tout": TIME,
        },
    )
    return path, {"q": q, "ffb": ffb, "other": other}


def test_simulink_signals_by_every_name(simulink_file):
    """One signal: the variable, .signals.values, .signals(1)[.values], var.label, the label
    alone; a struct array's signals: .signals(k)[.values], var.label, the label alone. Each
    loads exactly as written, with the struct's time."""
    path, arrays = simulink_file
    with open_source(path) as src:
        assert src.reader == "MATLAB v7"
        names = {
            "q": [
                "meas",
                "meas.signals.values",
                "meas.signals(1)",
                "meas.signals(1).values",
                "meas.q",
                "q",
            ],
            "ffb": ["scope.signals(1)", "scope.signals(1).values", "scope.Ffb", "Ffb"],
            "other": ["scope.signals(2)", "scope.signals(2).values"],
        }
        for key, sources in names.items():
            sigs = [src.find(s, "w") for s in sources]
            sig = sigs[0]
            assert sig is not None and all(s is sig for s in sigs), key
            assert sig.layout == SIMULINK
            values, time = sig.load(f"{path}: signal '{key}'")
            assert values.dtype == np.float64 and values.tobytes() == arrays[key].tobytes()
            assert time.shape == (T,) and time.tobytes() == TIME[:, 0].tobytes()
        assert src.find("meas", "w").name == "meas"
        assert src.find("Ffb", "w").name == "scope.Ffb"  # a labelled signal goes by its label
        assert src.find("scope.signals(2)", "w").name == "scope.signals(2)"
        assert src.find("scope", "w") is None  # several signals: the struct names none
        assert src.find("tout", "w").layout == ARRAY
        assert src.layouts() == [SIMULINK, ARRAY]
        assert src.texts["meas.blockName"] == "model/q"


def test_simulink_v73_from_h5py(tmp_path):
    """The same struct in MATLAB's v7.3 layout (h5py, column-major): values T x 6 as written,
    its time; the open file is closed by the context manager, and close() twice is harmless."""
    h5py = pytest.importorskip("h5py")
    q = RNG.normal(size=(T, 6))
    path = tmp_path / "sl73.mat"
    with h5py.File(path, "w", userblock_size=512) as f:
        g = f.create_group("meas")
        g.attrs["MATLAB_class"] = np.bytes_("struct")
        g.create_dataset("time", data=TIME.T).attrs["MATLAB_class"] = np.bytes_("double")
        s = g.create_group("signals")
        s.attrs["MATLAB_class"] = np.bytes_("struct")
        s.create_dataset("values", data=q.T).attrs["MATLAB_class"] = np.bytes_("double")
        label = s.create_dataset("label", data=np.array([[ord("q")]], dtype=np.uint16))
        label.attrs["MATLAB_class"] = np.bytes_("char")
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64".ljust(116) + b"\0" * 8 + b"\x00\x02IM")
    with open_source(path) as src:
        handle = src.handle
        assert src.reader == "MATLAB v7.3 (HDF5)" and handle.id.valid
        values, time = src.find("q", "w").load("w")
        assert values.tobytes() == q.tobytes() and time.tobytes() == TIME[:, 0].tobytes()
        assert src.layouts() == [SIMULINK]
    assert src.handle is None and not handle.id.valid
    src.close()


def test_simulink_struct_without_time(tmp_path):
    """A Structure (without time) saves time = []: the signal has no time of its own."""
    v = RNG.normal(size=(T, 2))
    path = tmp_path / "st.mat"
    scipy.io.savemat(path, {"s": {"time": np.zeros((0, 0)), "signals": {"values": v}}})
    values, time = open_source(path).find("s", "w").load("w")
    assert time is None and values.tobytes() == v.tobytes()


# ------------------------------------------------------------------ dSPACE
@pytest.fixture
def dspace_file(tmp_path):
    """A ControlDesk recording: two rasters (X(i).Data 1 x T), three signals (Y(k).Data 1 x T)
    named by model path, one with a Path field, one a '{label}' name, linked by Raster."""
    t_fast = np.arange(T)[None, :] / 2000.0
    t_slow = np.arange(T // 2)[None, :] / 1000.0
    data = {
        "qx": RNG.normal(size=(1, T)),
        "fz": RNG.normal(size=(1, T)),
        "cm": RNG.normal(size=(1, T // 2)),
    }
    xs = [
        {"Name": "Host 2 kHz", "Data": t_fast, "Raster": "Host 2 kHz"},
        {"Name": "Airmount", "Data": t_slow, "Raster": "Airmount"},
    ]
    ys = [
        {"Name": "Model Root/Sensors/q_x", "Data": data["qx"], "Raster": "Host 2 kHz", "Path": ""},
        {"Name": "Fz", "Data": data["fz"], "Raster": "Host 2 kHz", "Path": "Model Root/Ctrl/"},
        {"Name": "Airmount/{cm_z}", "Data": data["cm"], "Raster": "Airmount", "Path": ""},
    ]
    path = tmp_path / "ds.mat"
    scipy.io.savemat(path, {"run42": {"Description": "rec", "X": _records(xs), "Y": _records(ys)}})
    return path, data, {"fast": t_fast[0], "slow": t_slow[0]}


def test_dspace_signals_by_model_path_and_raster(dspace_file):
    """Y(k) by its full name, any trailing part of it, Path + Name, the '{label}', var.Y(k) and
    var.Y(k).Data; its time is the X of the same Raster; an X raster by its name."""
    path, data, times = dspace_file
    src = open_source(path)
    names = {
        "qx": ["Model Root/Sensors/q_x", "Sensors/q_x", "q_x", "run42.Y(1)", "run42.Y(1).Data"],
        "fz": ["Fz", "Model Root/Ctrl/Fz", "run42.Y(2)"],
        "cm": ["Airmount/{cm_z}", "cm_z", "run42.Y(3).Data"],
    }
    raster = {"qx": "fast", "fz": "fast", "cm": "slow"}
    for key, sources in names.items():
        sigs = [src.find(s, "w") for s in sources]
        assert all(s is sigs[0] for s in sigs) and sigs[0] is not None, key
        assert sigs[0].name == sources[0] and sigs[0].layout == DSPACE
        values, time = sigs[0].load("w")
        assert values.shape == (data[key].size, 1)  # a 1 x T row is T samples
        assert values[:, 0].tobytes() == data[key][0].tobytes()
        assert time.tobytes() == times[raster[key]].tobytes(), key
    fast, _ = src.find("Host 2 kHz", "w").load("w")
    assert src.find("Host 2 kHz", "w").name == "run42.X(1)"
    assert fast[:, 0].tobytes() == times["fast"].tobytes()
    assert src.layouts() == [DSPACE]


@pytest.mark.parametrize(
    ("link", "want"),
    [
        ({"XIndex": np.array([[2.0]]), "Raster": "A"}, 1),  # XIndex wins over Raster
        ({"XIndex": np.array([[9.0]]), "Raster": "B"}, 1),  # out of range: the Raster
        ({"Raster": "A"}, 0),
        ({"Raster": ""}, 1),  # no link: the only X as long as the signal
    ],
)
def test_dspace_raster_links(link, want):
    """Y(k)'s time: the X its 1-based XIndex names, else the X of its Raster, else the one X of
    the signal's length."""
    ta, tb = np.arange(6.0)[None, :], np.arange(4.0)[None, :] * 10.0
    xs = [{"Data": ta, "Raster": "A"}, {"Data": tb, "Raster": "B"}]
    y = {"Name": "s", "Data": np.ones((1, 4)), **link}
    src = SourceFile(Path("ds.mat"), "test", {"rec": {"X": xs, "Y": y}})
    assert src.find("s", "w").time is (ta, tb)[want]


def test_dspace_raster_fallbacks_without_links():
    """A single X is every signal's time; two X of the signal's length leave it without one."""
    t = np.arange(4.0)[None, :]
    one = SourceFile(
        Path("a.mat"), "t", {"r": {"X": {"Data": t}, "Y": {"Name": "s", "Data": t[:, :3]}}}
    )
    assert one.find("s", "w").time is t
    two = {"X": [{"Data": t}, {"Data": t * 2}], "Y": {"Name": "s", "Data": t}}
    assert SourceFile(Path("a.mat"), "t", {"r": two}).find("s", "w").time is None


# ------------------------------------------------------------------ other structs, cells
def test_struct_fields_and_cells_by_path(tmp_path):
    """Any struct's numeric fields by path (a.b.c, a.s(2).c), cells by index, texts by path;
    top-level arrays are 'array' signals, fields are not a layout."""
    c1, c2, arr = RNG.normal(size=(3, 1)), RNG.normal(size=(3, 2)), RNG.normal(size=(4, 2))
    cel = np.empty((1, 2), dtype=object)
    cel[0, 0], cel[0, 1] = arr, "txt"
    path = tmp_path / "f.mat"
    scipy.io.savemat(
        path,
        {
            "a": {"b": {"c": c1}, "s": _records([{"c": c1}, {"c": c2}]), "note": "hi"},
            "cel": cel,
            "x": arr,
        },
    )
    src = open_source(path)
    for name, want in (("a.b.c", c1), ("a.s(1).c", c1), ("a.s(2).c", c2), ("cel(1)", arr)):
        values, time = src.find(name, "w").load("w")
        assert time is None and values.tobytes() == want.tobytes(), name
    assert src.texts == {"a.note": "hi", "cel(2)": "txt"}
    assert src.find("x", "w").layout == ARRAY and src.find("a.b.c", "w").layout != ARRAY
    assert src.layouts() == [ARRAY]
    assert src.find("a.b", "w") is None and src.find("c", "w") is None  # no aliases for fields


# ------------------------------------------------------------------ Signal.load
@pytest.mark.parametrize(
    ("values", "time", "want"),
    [
        (np.arange(5.0), None, np.arange(5.0)[:, None]),
        (np.arange(5.0)[None, :], None, np.arange(5.0)[:, None]),  # a MATLAB row vector
        (np.array([[7.0]]), None, np.array([[7.0]])),
        (np.arange(10.0).reshape(2, 5), np.arange(5.0), np.arange(10.0).reshape(2, 5).T),
        (np.arange(10.0).reshape(5, 2), np.arange(5.0), np.arange(10.0).reshape(5, 2)),
        (np.arange(4.0).reshape(2, 2), np.arange(2.0), np.arange(4.0).reshape(2, 2)),  # square
        (np.arange(5, dtype=np.int16), None, np.arange(5.0)[:, None]),
        (np.array([True, False]), None, np.array([[1.0], [0.0]])),
    ],
    ids=["1d", "row", "scalar", "k-by-T", "T-by-k", "square", "int16", "logical"],
)
def test_signal_load_orientation(values, time, want):
    """Rows are samples: a row vector or a k x T signal (its time T long) is transposed, a
    T x k one is not; every class becomes float64."""
    got, t = Signal("s", values, time).load("w")
    assert got.dtype == np.float64 and got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    assert (t is None) == (time is None)


def test_signal_load_matrix_signal_time_last():
    """A Simulink matrix signal a x b x T is T x (a*b) in MATLAB's element order (column-major:
    column i + a*j is element (i, j))."""
    v = RNG.normal(size=(2, 3, T))
    got, t = Signal("m", v, TIME).load("w")
    assert got.shape == (T, 6) and t.shape == (T,)
    for i in range(2):
        for j in range(3):
            assert got[:, i + 2 * j].tobytes() == np.ascontiguousarray(v[i, j, :]).tobytes()


@pytest.mark.parametrize(
    ("values", "time", "expect"),
    [
        (np.ones((4, 2)) * 1j, None, "is complex; a log holds real values"),
        (np.zeros(3, dtype=[("a", "f8")]), None, "is not numeric (MATLAB class [('a', '<f8')])"),
        (
            np.ones((3, 4)),
            np.arange(5.0),
            "has 3 samples but its time vector has 5 (wrong dimensions)",
        ),
        (np.ones(4), np.arange(5.0), "has 4 samples but its time vector has 5 (wrong dimensions)"),
        (
            np.ones((2, 3, 4)),
            np.arange(5.0),
            "has shape (2, 3, 4); expected samples x columns with 5 samples (its time vector)",
        ),
        (np.ones((2, 3, 4, 5)), None, "has shape (2, 3, 4, 5); expected samples x columns"),
    ],
    ids=["complex", "record", "columns", "vector", "3d", "4d"],
)
def test_signal_load_errors(values, time, expect):
    """Values no log can hold are one line after ``where`` (which names file and signal)."""
    where = "run.mat: signal 'q' for q"
    msg = _error(Signal("q", values, time).load, where)
    assert msg == f"{where}: {expect}"


# ------------------------------------------------------------------ find
def test_ambiguous_label_and_regular_expressions():
    """A label two structs share names neither (the error lists both); an exact name beats an
    alias; ``re:`` must match one signal, searching full names and then aliases."""
    t = np.arange(3.0)[:, None]
    tree = {
        "a": {"time": t, "signals": {"values": t, "label": "q"}},
        "b": {"time": t, "signals": {"values": t * 2, "label": "q"}},
        "c": {"time": t, "signals": {"values": t * 3, "label": "x1"}},
        **{f"x{k}": t * k for k in range(1, 9)},
    }
    src = SourceFile(Path("run.mat"), "test", tree)
    where = "run.mat: signal 'q' for q"
    msg = _error(src.find, "q", where)
    assert msg == f"{where}: 'q' names 2 signals ('a', 'b'); give the full name"
    assert src.find("x1", where) is src.signals["x1"]  # the variable, not c's label
    assert src.find("  a.q ", where) is src.find("a", where)  # blanks around a name
    assert src.find("re:^b$", where) is src.find("b", where)
    msg = _error(src.find, "re:^x", where)
    assert msg == (
        f"{where}: 're:^x' matches 8 signals ('x1', 'x2', 'x3', 'x4', 'x5', 'x6', ...); "
        "make it match one"
    )
    msg = _error(src.find, "re:^q$", where)  # no full name matches: the aliases, two signals
    assert "'re:^q$' matches 2 signals ('a', 'b')" in msg
    msg = _error(src.find, "re:[", where)
    assert msg.startswith(f"{where}: bad regular expression 're:['")
    assert src.find("nothing", where) is None and src.find("re:nothing", where) is None


def test_regex_falls_back_to_aliases():
    """``re:`` on a label: no full name ends in 'q_x', its alias does."""
    t = np.arange(3.0)[None, :]
    tree = {"r": {"X": {"Data": t}, "Y": {"Name": "Model Root/Sensors/q_x", "Data": t}}}
    src = SourceFile(Path("d.mat"), "test", tree)
    assert src.find("re:^q_x$", "w") is src.find("Model Root/Sensors/q_x", "w")


def test_matlab_objects_are_errors_saying_how_to_re_export(tmp_path):
    """Naming an object, or a path into it, is the object's one-line message (a sparse matrix:
    save it full); a name that only starts like the object is just not found."""
    path = tmp_path / "o.mat"
    scipy.io.savemat(path, {"sp": scipy.sparse.csc_matrix(np.eye(2)), "x": np.ones((2, 1))})
    src = open_source(path)
    where = f"{path}: signal 'sp' for q"
    assert _error(src.find, "sp", where) == (
        f"{where}: variable 'sp' is a sparse matrix; save it as full(...) instead"
    )
    tree = {"logsout": ObjectNode("Simulink.SimulationData.Dataset"), "x": np.ones((2, 1))}
    src = SourceFile(path, "test", tree)
    want = object_message(where, "logsout", "Simulink.SimulationData.Dataset")
    assert want.startswith(
        f"{where}: variable 'logsout' is a MATLAB Simulink.SimulationData.Dataset object, "
        "which cannot be read outside MATLAB; re-export it as plain arrays"
    )
    assert "save('file.mat', 's', '-v7')" in want and "\n" not in want
    for name in ("logsout", "logsout.getElement", "logsout(2)", "re:logsout"):
        assert _error(src.find, name, where) == want, name
    assert src.find("logsoutX", where) is None
    assert src.objects == {"logsout": "Simulink.SimulationData.Dataset"}


def test_available_lists_what_the_file_has():
    """Top-level names first (12, then how many more), else every name; the objects it cannot
    read; 'no numeric variables' for nothing."""
    tree = {f"v{k:02d}": np.ones((2, 1)) for k in range(15)}
    src = SourceFile(Path("a.mat"), "test", tree)
    assert src.available() == ", ".join(f"v{k:02d}" for k in range(12)) + ", ... (3 more)"
    assert src.available(limit=20) == ", ".join(f"v{k:02d}" for k in range(15))
    nested = SourceFile(Path("a.mat"), "test", {"s": {"a": np.ones(2), "b": np.ones(2)}})
    assert nested.available() == "s.a, s.b"
    tree = {"x": np.ones(2), **{f"o{k}": ObjectNode("timeseries") for k in range(4)}}
    text = SourceFile(Path("a.mat"), "test", tree).available()
    assert (
        text
        == "x; MATLAB objects it cannot read: o0 (timeseries), o1 (timeseries), o2 (timeseries)"
    )
    assert SourceFile(Path("a.mat"), "test", {"t": "text"}).available() == "no numeric variables"


def test_available_with_only_objects_reads_as_a_sentence():
    """A file of objects alone says so without a dangling separator."""
    src = SourceFile(Path("a.mat"), "test", {"logsout": ObjectNode("Dataset")})
    text = src.available()
    assert "logsout (Dataset)" in text and not text.startswith(";")


# ------------------------------------------------------------------ open_source
def test_npz_and_text_files(tmp_path):
    """A flat .npz (any case of suffix): arrays as signals, a 0-d string as text. CSV, TSV and
    .txt: columns by header, and a header's unit suffix is an alias; two columns sharing a
    name without unit are ambiguous."""
    x = RNG.normal(size=(5, 6))
    path = tmp_path / "a.NPZ"
    with open(path, "wb") as fh:  # np.savez would append '.npz' to the name
        np.savez(fh, q=x, meta=np.array('{"a": 1}'))
    src = open_source(path)
    assert src.reader == "flat .npz" and src.texts == {"meta": '{"a": 1}'}
    assert src.find("q", "w").load("w")[0].tobytes() == x.tobytes()
    for suffix, sep, label in ((".csv", ",", "','"), (".tsv", "\t", "tab"), (".txt", ";", "';'")):
        p = tmp_path / f"log{suffix}"
        p.write_text(
            sep.join(["t [s]", "q_x (mm)", "q_y"]) + "\n" + sep.join(["0", "1.5", "2"]) + "\n"
        )
        src = open_source(p)
        assert src.reader == f"CSV ({label}-separated)", suffix
        assert src.find("q_x", "w") is src.find("q_x (mm)", "w")
        assert src.find("t", "w").load("w")[0].tolist() == [[0.0]]
        assert src.layouts() == [ARRAY]
    p = tmp_path / "dup.csv"
    p.write_text("q_x [mm],q_x (m)\n1,2\n")
    where = f"{p}: signal 'q_x' for q"
    assert "'q_x' names 2 signals ('q_x [mm]', 'q_x (m)'); give the full name" in _error(
        open_source(p).find, "q_x", where
    )


@pytest.mark.parametrize(
    ("name", "expect"),
    [
        ("folder.mat", "file not found"),  # a directory is no file
        ("a.h5", "unsupported file type '.h5' (use .mat (v7 or v7.3), .npz or .csv)"),
        ("a", "unsupported file type ''"),
    ],
)
def test_open_source_errors(tmp_path, name, expect):
    """What cannot be opened is one line naming the path."""
    path = tmp_path / name
    if name.endswith(".mat"):
        path.mkdir()
    else:
        path.write_bytes(b"\x89HDF\r\n\x1a\n")
    msg = _error(open_source, path)
    assert msg.startswith(f"{path}: {expect}"), msg
