"""napas_gpt.report.callbacks: a finished multirun's metrics.json files become summary.md,
summary.csv and summary_bfr.png in the sweep directory, and the Hydra callback that
conf/train.yaml registers does it when the sweep ends."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib.image
import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from napas_gpt.errors import NapasError
from napas_gpt.report import callbacks
from napas_gpt.report.callbacks import SWEEP_COLUMNS, SweepSummary, summarize_sweep

CONF = Path(__file__).resolve().parents[2] / "conf"

RUNS = [
    {"kernel": "rbf", "model": "exact", "n_train": 1587, "bfr_val": 61.234, "bfr_ceiling": 93.1},
    {"kernel": "linear_rbf", "model": "exact", "n_train": 1587, "bfr_val": 74.5},
    {"kernel": "linear_rbf_periodic", "model": "sparse", "num_inducing": 256, "bfr_val": 88.0},
]


@pytest.fixture
def sweep(tmp_path):
    """A multirun directory as Hydra leaves it: one subdirectory per job (out of order)."""
    for i, metrics in reversed(list(enumerate(RUNS))):
        job = tmp_path / f"{i}_kernel={metrics['kernel']}"
        job.mkdir()
        (job / "metrics.json").write_text(json.dumps(metrics))
    (tmp_path / "multirun.yaml").write_text("hydra: {}\n")
    return tmp_path


def test_summarize_sweep_writes_the_three_summaries(sweep, monkeypatch):
    """summary.md / .csv hold one row per job (sorted by path) in the sweep columns, each
    Markdown row with exactly one cell per column; summary_bfr.png is a valid PNG drawn
    with the first run's noise ceiling; nothing else is left in the directory."""
    ceilings = []
    original = callbacks.plot_ablation

    def record(rows, path, *, ceiling=None):
        ceilings.append(ceiling)
        return original(rows, path, ceiling=ceiling)

    monkeypatch.setattr(callbacks, "plot_ablation", record)
    md, cs, png = summarize_sweep(str(sweep))
    assert (md, cs, png) == (sweep / "summary.md", sweep / "summary.csv", sweep / "summary_bfr.png")
    lines = md.read_text().splitlines()
    assert len(lines) == 2 + len(RUNS)
    for line in lines:
        assert (line.startswith("| ") and line.endswith(" |")) or line.startswith("|---")
        assert line.count("|") == len(SWEEP_COLUMNS) + 1
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    assert header == list(SWEEP_COLUMNS)
    kernels = [line.split("|")[1].strip() for line in lines[2:]]
    assert kernels == [r["kernel"] for r in RUNS]
    assert lines[2].split("|")[1 + SWEEP_COLUMNS.index("bfr_val")].strip() == "61.23"
    with cs.open(newline="") as f:
        table = list(csv.DictReader(f))
    assert [row["kernel"] for row in table] == [r["kernel"] for r in RUNS]
    assert list(table[0]) == list(SWEEP_COLUMNS)
    assert table[2]["num_inducing"] == "256" and table[0]["num_inducing"] == ""
    assert ceilings == [93.1]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert matplotlib.image.imread(png).ndim == 3
    expected = {f"{i}_kernel={r['kernel']}" for i, r in enumerate(RUNS)}
    expected |= {"multirun.yaml", "summary.md", "summary.csv", "summary_bfr.png"}
    assert {p.name for p in sweep.iterdir()} == expected


def test_a_second_summary_replaces_the_first(sweep):
    """Summaries are written atomically: running again (a job added) replaces them whole."""
    summarize_sweep(sweep)
    job = sweep / "3_kernel=periodic"
    job.mkdir()
    (job / "metrics.json").write_text(
        json.dumps({"kernel": "periodic", "model": "exact", "bfr_val": 50.0})
    )
    md, _, _ = summarize_sweep(sweep)
    assert len(md.read_text().splitlines()) == 2 + len(RUNS) + 1
    assert not [p for p in sweep.iterdir() if p.name.startswith(".")]


def test_an_empty_sweep_is_a_one_line_error(tmp_path):
    with pytest.raises(NapasError, match="no metrics.json found"):
        summarize_sweep(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_the_callback_summarizes_the_sweep_directory_of_its_config(sweep, capsys):
    """on_multirun_end summarizes config.hydra.sweep.dir and prints where summary.md is."""
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}})
    SweepSummary().on_multirun_end(config)
    assert capsys.readouterr().out == f"sweep summary: {sweep / 'summary.md'}\n"
    assert (sweep / "summary.csv").is_file() and (sweep / "summary_bfr.png").is_file()


def test_train_config_registers_the_callback():
    """conf/train.yaml's hydra.callbacks instantiates a SweepSummary (Hydra calls it at
    the end of ``train.py -m``)."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="train", return_hydra_config=True)
    targets = {name: c._target_ for name, c in cfg.hydra.callbacks.items()}
    assert targets == {"sweep_summary": "napas_gpt.report.callbacks.SweepSummary"}
    assert isinstance(instantiate(cfg.hydra.callbacks.sweep_summary), SweepSummary)


def test_a_failed_job_is_listed_and_the_sweep_exits_2(sweep, capsys):
    """A job that failed (its error.json, as scripts/train.py writes it in a sweep) is
    listed under the table; the rest are summarized; the callback ends with exit code 2."""
    from napas_gpt.report.tables import record_failed_job

    failed = sweep / "3"
    failed.mkdir()
    record_failed_job(failed, ["train.lr=-1"], NapasError("train: lr must be positive"))
    md, _, _ = summarize_sweep(sweep)
    text = md.read_text()
    assert len(text.split("\n\n")[0].splitlines()) == 2 + len(RUNS)
    assert "1 job(s) failed:" in text and "- `3` (train.lr=-1): train: lr must be positive" in text
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}})
    with pytest.raises(SystemExit) as done:
        SweepSummary().on_multirun_end(config)
    assert done.value.code == 2 and "1 job(s) of the sweep failed" in capsys.readouterr().err


def test_a_sweep_where_every_job_failed_still_gets_its_list(tmp_path):
    from napas_gpt.report.tables import record_failed_job

    record_failed_job(tmp_path / "0", [], NapasError("boom"))
    outputs = summarize_sweep(tmp_path)
    assert len(outputs) == 2 and "- `0` (no overrides): boom" in outputs[0].read_text()


@pytest.mark.parametrize("content", ["{}", "[1, 2]", '{"kernel": "rbf"}'])
def test_a_metrics_file_of_no_training_run_is_one_line(tmp_path, content):
    job = tmp_path / "0"
    job.mkdir()
    (job / "metrics.json").write_text(content)
    with pytest.raises(NapasError, match=r"0/metrics.json: not a run's metrics \((no|not a JSON)"):
        summarize_sweep(tmp_path)


def test_jobs_are_in_number_order():
    """Job folders are the job number only (conf/train.yaml): 2 sorts before 10."""
    from napas_gpt.report.tables import _natural

    assert sorted(["10", "2", "1"], key=_natural) == ["1", "2", "10"]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="train", return_hydra_config=True)
    assert OmegaConf.to_container(cfg.hydra.sweep)["subdir"] == "${hydra.job.num}"
