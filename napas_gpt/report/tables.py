"""Markdown and CSV tables from lists of metric dicts (sweep summaries)."""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from napas_gpt.errors import NapasError
from napas_gpt.io import atomic_write_json, atomic_write_text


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


#: What a failed job of a sweep leaves in its folder instead of ``metrics.json``.
FAILED_JOB_FILE = "error.json"


def _natural(path: Path) -> list[Any]:
    """Sort key: job folders 2 before 10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path))]


def collect_metrics(
    root: str | Path, *, allow_empty: bool = False, required: Sequence[str] = ()
) -> list[dict[str, Any]]:
    """All ``metrics.json`` below ``root`` (a Hydra multirun directory), in job order.

    A file that is not a JSON object, or lacks a ``required`` key, is a one-line NapasError
    naming it.
    """
    root = Path(root)
    if not root.is_dir():
        raise NapasError(f"{root}: no such sweep folder")
    files = sorted(root.rglob("metrics.json"), key=_natural)
    if not files and not allow_empty:
        raise NapasError(f"{root}: no metrics.json found (is this a multirun directory?)")
    rows = []
    for f in files:
        try:
            row = json.loads(f.read_text())
        except json.JSONDecodeError as err:
            raise NapasError(f"{f}: not valid JSON ({err.msg})") from None
        if not isinstance(row, dict):
            raise NapasError(f"{f}: not a run's metrics (not a JSON object)")
        missing = [k for k in required if k not in row]
        if missing:
            raise NapasError(f"{f}: not a run's metrics (no {', '.join(missing)})")
        row["run_dir"] = str(f.parent)
        rows.append(row)
    return rows


def record_failed_job(job_dir: str | Path, overrides: Sequence[str], error: BaseException) -> Path:
    """Write :data:`FAILED_JOB_FILE` into a failed sweep job's folder (what
    :func:`collect_failures` reads back)."""
    return atomic_write_json(
        Path(job_dir) / FAILED_JOB_FILE, {"overrides": list(overrides), "error": str(error)}
    )


def collect_failures(root: str | Path) -> list[dict[str, Any]]:
    """The failed jobs of a sweep: ``{"run_dir", "overrides", "error"}`` from each
    :data:`FAILED_JOB_FILE`, in job order."""
    out = []
    for f in sorted(Path(root).rglob(FAILED_JOB_FILE), key=_natural):
        try:
            row = json.loads(f.read_text())
        except json.JSONDecodeError:
            row = {}
        row = row if isinstance(row, dict) else {}
        out.append(
            {
                "run_dir": str(f.parent),
                "overrides": row.get("overrides", []),
                "error": str(row.get("error", "unreadable error.json")),
            }
        )
    return out


def write_tables(
    rows: Sequence[dict[str, Any]], columns: Sequence[str], stem: str | Path, md_footer: str = ""
) -> tuple[Path, Path]:
    """``<stem>.md`` (the table, then ``md_footer``) and ``<stem>.csv``, each atomically."""
    stem = Path(stem)
    md = atomic_write_text(stem.with_suffix(".md"), markdown_table(rows, columns) + md_footer)
    cs = atomic_write_text(stem.with_suffix(".csv"), csv_text(rows, columns))
    return md, cs
