"""CSV (or ``;`` / tab separated) text with one header row, as a tree of columns.

Each column is a variable named by its header (``q_x``); a header carrying its unit, such as
``q_x [mm]`` or ``q_x (mm)``, is also found as ``q_x`` (the unit still comes from the
mapping). Empty cells and ``NaN`` are NaN (a dropout); any other text is an error naming the
row and the column.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.errors import NapasError

__all__ = ["read_csv", "strip_unit"]

_UNIT_SUFFIX = re.compile(r"\s*[\[(][^\])]*[\])]\s*$")


def strip_unit(header: str) -> str:
    """``'q_x [mm]'`` -> ``'q_x'``."""
    return _UNIT_SUFFIX.sub("", header).strip()


def _number(text: str) -> float:
    text = text.strip()
    if text == "" or text.lower() in ("nan", "na"):
        return float("nan")
    if "_" in text:  # Python's float() reads '1_000' as 1000; a logger's CSV does not mean that
        raise ValueError(text)
    return float(text)


def read_csv(path: Path) -> tuple[dict[str, Any], str]:
    """``(tree, reader label)``: ``{header: (T, 1) float64}`` in the file's column order."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise NapasError(f"{path}: cannot read CSV file ({err})") from None
    # The file's line numbers of what is kept, for errors that point at the line to look at.
    numbered = [
        (k + 1, ln)
        for k, ln in enumerate(text.splitlines())
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    lines = [ln for _, ln in numbered]
    if len(lines) < 2:
        raise NapasError(f"{path}: CSV file needs a header row and data rows")
    try:
        dialect = csv.Sniffer().sniff(lines[0], delimiters=",;\t")
        delimiter = dialect.delimiter
    except csv.Error:
        delimiter = ","
    rows = list(csv.reader(lines, delimiter=delimiter))
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header) or any(h == "" for h in header):
        dup = sorted({h for h in header if header.count(h) > 1 or h == ""})
        raise NapasError(f"{path}: CSV header has empty or repeated column names {dup}")
    try:  # the fast path; the loop below finds the cell at fault (or reads empty cells as NaN)
        values = np.loadtxt(lines[1:], delimiter=delimiter, ndmin=2, dtype=np.float64)
        if values.shape[1] != len(header):
            raise ValueError("width")
    except ValueError:
        values = _slow(path, rows, header, [k for k, _ in numbered])
    tree = {name: values[:, j : j + 1].copy() for j, name in enumerate(header)}
    return tree, f"CSV ({'tab' if delimiter == chr(9) else repr(delimiter)}-separated)"


def _slow(
    path: Path, rows: list[list[str]], header: list[str], line_numbers: list[int]
) -> np.ndarray:
    """The cells one by one: empty cells are NaN, a bad cell is an error naming the file's
    line (``line_numbers``: of each row, comments and blank lines counted) and column."""
    values = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:]):
        line = line_numbers[i + 1]
        if len(row) != len(header):
            raise NapasError(
                f"{path}: CSV row {line} has {len(row)} fields, the header has {len(header)}"
            )
        for j, cell in enumerate(row):
            try:
                values[i, j] = _number(cell)
            except ValueError:
                raise NapasError(
                    f"{path}: CSV row {line}, column '{header[j]}': {cell.strip()!r} is not a number"
                ) from None
    return values
