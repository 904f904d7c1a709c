"""Markdown and CSV tables from lists of metric dicts (sweep summaries)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from napas_gpt.errors import NapasError
from napas_gpt.io import atomic_write_text


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.2f}"
    return "" if v is None else str(v)


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """A markdown table of ``rows`` (dicts) in ``columns``; a ``|`` in a name or value is
    escaped, so it cannot split a cell."""
    head = "| " + " | ".join(_cell(c) for c in columns) + " |\n|" + "---|" * len(columns) + "\n"
    body = "".join("| " + " | ".join(_cell(_fmt(r.get(c))) for c in columns) + " |\n" for r in rows)
    return head + body


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def csv_text(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for r in rows:
        writer.writerow({c: r.get(c) for c in columns})
    return buf.getvalue()


def collect_metrics(root: str | Path) -> list[dict[str, Any]]:
    """All ``metrics.json`` below ``root`` (a Hydra multirun directory), sorted by path."""
    root = Path(root)
    files = sorted(root.rglob("metrics.json"))
    if not files:
        raise NapasError(f"{root}: no metrics.json found (is this a multirun directory?)")
    rows = []
    for f in files:
        try:
            row = json.loads(f.read_text())
        except json.JSONDecodeError as err:
            raise NapasError(f"{f}: not valid JSON ({err.msg})") from None
        row["run_dir"] = str(f.parent)
        rows.append(row)
    return rows


def write_tables(
    rows: Sequence[dict[str, Any]], columns: Sequence[str], stem: str | Path
) -> tuple[Path, Path]:
    stem = Path(stem)
    md = atomic_write_text(stem.with_suffix(".md"), markdown_table(rows, columns))
    cs = atomic_write_text(stem.with_suffix(".csv"), csv_text(rows, columns))
    return md, cs
