"""napas_gpt.report.tables: the sweep summaries (Markdown and CSV from metrics.json files)."""

from __future__ import annotations

import json

import pytest

from napas_gpt.errors import NapasError
from napas_gpt.report.tables import collect_metrics, markdown_table, write_tables


def test_sweep_summary_from_a_multirun_directory(tmp_path):
    for i, bfr in enumerate([85.77, 0.004]):
        run = tmp_path / str(i)
        run.mkdir()
        (run / "metrics.json").write_text(json.dumps({"kernel": f"k{i}", "bfr": bfr}))
    rows = collect_metrics(tmp_path)
    assert [r["run_dir"] for r in rows] == [str(tmp_path / "0"), str(tmp_path / "1")]
    md, cs = write_tables(rows, ["kernel", "bfr", "missing"], tmp_path / "summary")
    assert md.read_text().splitlines() == [
        "| kernel | bfr | missing |",
        "|---|---|---|",
        "| k0 | 85.77 |  |",
        "| k1 | 0.004 |  |",
    ]
    assert cs.read_text().splitlines() == ["kernel,bfr,missing", "k0,85.77,", "k1,0.004,"]


def test_large_and_small_values_keep_their_digits():
    assert markdown_table([{"v": 12345.6}, {"v": 1.5e-7}], ["v"]).splitlines()[2:] == [
        "| 1.235e+04 |",
        "| 1.5e-07 |",
    ]


def test_no_runs_or_bad_json_is_one_line(tmp_path):
    with pytest.raises(NapasError, match="no metrics.json found"):
        collect_metrics(tmp_path)
    (tmp_path / "metrics.json").write_text("{not json")
    with pytest.raises(NapasError, match="metrics.json: not valid JSON"):
        collect_metrics(tmp_path)


def test_a_pipe_in_a_name_or_value_does_not_split_a_cell():
    """Every row keeps one cell per column when a kernel name or a column holds ``|``."""
    text = markdown_table([{"kernel": "rbf|periodic", "a|b": 1.0}], ["kernel", "a|b"])
    head, rule, row = text.splitlines()
    unescaped = [line.replace("\\|", "") for line in (head, rule, row)]
    assert [line.count("|") for line in unescaped] == [3, 3, 3]
    assert "rbf\\|periodic" in row and "a\\|b" in head
