"""napas_gpt.data.lab.csvfile: files written with Python's ``csv`` module (the oracle) come back
as ``{header: (T, 1) float64}`` whose values are bit for bit ``float(cell)``, in column order,
for each delimiter, quoting, BOM, line ending and comment style; every malformed file is a
one-line NapasError naming the file and the row / column at fault."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from napas_gpt.data.lab.csvfile import read_csv, strip_unit
from napas_gpt.errors import NapasError


def _values(n: int = 25, seed: int = 0) -> np.ndarray:
    """(n, 3) values over many magnitudes: a text round trip must keep every bit."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-300, 300, size=(n, 3))
    a[0] = [0.0, -0.0, 5e-324]  # zero, negative zero, the smallest subnormal
    a[1] = [1.7976931348623157e308, -2.2250738585072014e-308, 0.1]
    return a


def _write(path, rows, **fmt):
    with open(path, "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh, **fmt).writerows(rows)
    return path


def _oracle(path, delimiter: str) -> dict[str, list[float]]:
    """What Python's csv module and float() read from the file (comments and blanks skipped)."""
    with open(path, newline="", encoding="utf-8-sig") as fh:
        lines = [ln for ln in fh.read().splitlines() if ln.strip() and not ln.startswith("#")]
    rows = list(csv.reader(lines, delimiter=delimiter))
    names = [h.strip() for h in rows[0]]
    return {
        n: [float(r[j]) if r[j].strip() else math.nan for r in rows[1:]]
        for j, n in enumerate(names)
    }


def _same(tree: dict, want: dict) -> None:
    assert list(tree) == list(want)  # the file's column order
    for name, column in tree.items():
        assert column.dtype == np.float64 and column.shape == (len(want[name]), 1), name
        np.testing.assert_array_equal(column[:, 0], np.array(want[name]), err_msg=name)
        # bit for bit, so -0.0 stays -0.0
        assert column[:, 0].tobytes() == np.array(want[name]).tobytes(), name


@pytest.mark.parametrize(
    ("header", "name"),
    [
        ("q_x [mm]", "q_x"),
        ("q_x (mm)", "q_x"),
        ("Fz [N] ", "Fz"),
        ("  t [s]", "t"),
        ("a [m/s^2]", "a"),
        ("q_x", "q_x"),
        ("f(t)x", "f(t)x"),  # brackets inside a name are not a unit
        ("p (1) [m]", "p (1)"),  # only the last bracket is the unit
        ("Model Root/Sensors/q_x [mm]", "Model Root/Sensors/q_x"),
    ],
)
def test_strip_unit(header, name):
    """A trailing ``[unit]`` or ``(unit)`` is dropped, and only that."""
    assert strip_unit(header) == name


@pytest.mark.parametrize(
    ("delimiter", "label"),
    [(",", "CSV (','-separated)"), (";", "CSV (';'-separated)"), ("\t", "CSV (tab-separated)")],
)
def test_values_are_exactly_what_csv_and_float_read(tmp_path, delimiter, label):
    """repr() and %.17g text of any double comes back as that double, for each delimiter the
    header shows; the reader names the delimiter it found."""
    a = _values()
    rows = [["time", "q_x [mm]", "Fz (N)"]]
    rows += [[repr(float(r[0])), f"{r[1]:.17g}", repr(float(r[2]))] for r in a]
    path = _write(tmp_path / "a.csv", rows, delimiter=delimiter)
    tree, reader = read_csv(path)
    assert reader == label
    _same(tree, _oracle(path, delimiter))
    np.testing.assert_array_equal(np.hstack(list(tree.values())), a)


def test_empty_and_nan_cells_are_dropouts(tmp_path):
    """Empty cells, blanks, ``NaN``, ``nan`` and ``NA`` are NaN (the cell-by-cell path); every
    other cell is the same double the fast path reads."""
    a = _values()
    rows = [["a", "b", "c"]] + [[repr(float(v)) for v in r] for r in a]
    fast, _ = read_csv(_write(tmp_path / "fast.csv", rows))
    for i, cell in enumerate(["", " ", "NaN", "nan", "NA"]):
        rows[4 + i][1] = cell  # data rows 3..7 (row 0 is the header)
    slow, _ = read_csv(_write(tmp_path / "slow.csv", rows))
    want = fast["b"][:, 0].copy()
    want[3:8] = np.nan
    np.testing.assert_array_equal(slow["b"][:, 0], want)  # NaN == NaN here
    assert np.isnan(slow["b"][3:8]).all() and not np.isnan(slow["b"][8:]).any()
    for name in ("a", "c"):
        assert slow[name].tobytes() == fast[name].tobytes()


def test_quoting_bom_crlf_whitespace_and_comments(tmp_path):
    """A spreadsheet's export: every cell quoted, a UTF-8 BOM, CRLF line ends, spaces around
    the header names, '#' comment lines and blank lines, which are not rows."""
    a = _values(n=6)
    buf = io.StringIO()
    writer = csv.writer(buf, quoting=csv.QUOTE_ALL, lineterminator="\r\n")
    writer.writerow([" time ", " q_x [mm]", "Fz"])
    writer.writerows([repr(float(v)) for v in r] for r in a[:3])
    text = "# exported by the lab PC\r\n" + buf.getvalue() + "\r\n  # pause\r\n"
    buf = io.StringIO()
    csv.writer(buf, quoting=csv.QUOTE_ALL, lineterminator="\r\n").writerows(
        [repr(float(v)) for v in r] for r in a[3:]
    )
    path = tmp_path / "a.csv"
    path.write_bytes((text + buf.getvalue()).encode("utf-8-sig"))
    assert path.read_bytes().startswith(b"\xef\xbb\xbf") and b'"' in path.read_bytes()
    tree, reader = read_csv(path)
    assert reader == "CSV (','-separated)"
    assert list(tree) == ["time", "q_x [mm]", "Fz"]  # the name keeps its unit; stripped of blanks
    np.testing.assert_array_equal(np.hstack(list(tree.values())), a)


def test_one_column_and_one_row(tmp_path):
    """A single column (no delimiter to find: ',') and a single data row keep their (T, 1) shape."""
    tree, reader = read_csv(_write(tmp_path / "a.csv", [["time"], ["0.5"], ["0.25"]]))
    assert reader == "CSV (','-separated)"
    assert tree["time"].shape == (2, 1) and tree["time"][:, 0].tolist() == [0.5, 0.25]
    tree, _ = read_csv(_write(tmp_path / "b.csv", [["a", "b"], ["1.5", "-2"]]))
    assert {k: v.shape for k, v in tree.items()} == {"a": (1, 1), "b": (1, 1)}
    assert (tree["a"][0, 0], tree["b"][0, 0]) == (1.5, -2.0)


def _error(path) -> str:
    with pytest.raises(NapasError) as err:
        read_csv(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    return msg


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("a,b\n", "CSV file needs a header row and data rows"),
        ("# only a comment\n\n", "CSV file needs a header row and data rows"),
        ("a,,b\n1,2,3\n", "CSV header has empty or repeated column names ['']"),
        ("a,b,\n1,2,\n", "CSV header has empty or repeated column names ['']"),
        ("q,f,q\n1,2,3\n", "CSV header has empty or repeated column names ['q']"),
        ("a,b\n1,2\n3\n", "CSV row 3 has 1 fields, the header has 2"),
        ("a,b\n1,2,3\n4,5,6\n", "CSV row 2 has 3 fields, the header has 2"),
        ("a,b\n1,2\n3,oops\n", "CSV row 3, column 'b': 'oops' is not a number"),
        ("a;b\n1,5;2\n", "CSV row 2, column 'a': '1,5' is not a number"),  # a decimal comma
        ("t\tq [mm]\n0\t1\n1\t1.2.3\n", "CSV row 3, column 'q [mm]': '1.2.3' is not a number"),
    ],
    ids=[
        "no-rows",
        "only-comment",
        "empty-name",
        "trailing-delimiter",
        "repeated",
        "short-row",
        "wide-rows",
        "text",
        "decimal-comma",
        "tab-text",
    ],
)
def test_malformed_file_is_one_line(tmp_path, text, expect):
    """Each problem is one line naming the file and, for a cell, its row (the header is row 1)
    and its column."""
    path = tmp_path / "bad.csv"
    path.write_text(text)
    assert expect in _error(path)


def test_unreadable_file_is_one_line(tmp_path):
    """Text that is not UTF-8 (a Windows export's latin-1 'µ') and a directory are NapasErrors."""
    path = tmp_path / "latin1.csv"
    path.write_bytes("q [µm]\n1\n".encode("latin-1"))
    assert "cannot read CSV file (" in _error(path) and "utf-8" in _error(path)
    assert "cannot read CSV file (" in _error(tmp_path)


def test_error_row_is_the_files_line_after_comments(tmp_path):
    """The row an error names is the line to look at in the file, comment lines included."""
    path = tmp_path / "c.csv"
    path.write_text("# exported by ControlDesk\n# units: mm\nt,q\n0,1\n1,oops\n")
    assert "CSV row 5, column 'q': 'oops' is not a number" in _error(path)


def test_a_digit_separator_is_not_a_number(tmp_path):
    """``1_000`` is text to a logger, although Python's ``float()`` reads it as 1000."""
    path = tmp_path / "u.csv"
    path.write_text("t,q\n0,1\n1,1_000\n")
    assert "CSV row 3, column 'q': '1_000' is not a number" in _error(path)
