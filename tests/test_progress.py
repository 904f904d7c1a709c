"""Tests of napas_gpt.progress: a bar written to a file redraws rarely, on a tty often;
a stage log prints a start and an end line per stage and records its seconds."""

from __future__ import annotations

import io
import time

import pytest

from napas_gpt.progress import LOG_INTERVAL_S, StageLog, progress_bar


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _redraws(stream: io.StringIO, steps: int, pause: float) -> int:
    bar = progress_bar(range(steps), desc="fit", file=stream)
    for _ in bar:
        bar.set_postfix(nll="0.5", refresh=False)
        time.sleep(pause)
    bar.close()
    return stream.getvalue().count("\r")


def test_log_file_gets_few_lines_terminal_gets_updates():
    # 2.5 s of work: on a terminal a redraw a second, in a log file only the start and end.
    assert LOG_INTERVAL_S >= 5.0
    assert _redraws(io.StringIO(), 100, 0.025) <= 3
    assert _redraws(_Tty(), 100, 0.025) >= 4


def test_disabled_bar_writes_nothing():
    stream = io.StringIO()
    bar = progress_bar(range(5), desc="fit", enabled=False, file=stream)
    assert list(bar) == list(range(5)) and stream.getvalue() == ""


def test_stage_log_prints_each_stage_and_records_its_time():
    stream, record = io.StringIO(), {}
    stages = StageLog("job", 2, file=stream)
    with stages.stage("first", record, "first_s"):
        time.sleep(0.02)
    with pytest.raises(RuntimeError), stages.stage("second", record):
        raise RuntimeError("stage failed")
    lines = stream.getvalue().splitlines()
    assert lines[0] == "job [1/2] first ..." and lines[1].startswith("job [1/2] first ")
    assert lines[1].endswith(" s") and lines[2] == "job [2/2] second ..." and len(lines) == 4
    assert record["first_s"] >= 0.02 and "second" in record  # also timed on error


def test_disabled_stage_log_writes_nothing_but_still_times():
    stream, record = io.StringIO(), {}
    with StageLog("job", 1, enabled=False, file=stream).stage("only", record, "k"):
        pass
    assert stream.getvalue() == "" and record["k"] >= 0.0
