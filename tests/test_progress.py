"""Tests of napas_gpt.progress: a bar written to a file redraws rarely, on a tty often."""

from __future__ import annotations

import io
import time

from napas_gpt.progress import LOG_INTERVAL_S, progress_bar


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
