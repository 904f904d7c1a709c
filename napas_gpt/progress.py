"""Progress bars that suit both a terminal and a log file.

On a terminal a bar redraws at most once a second. Written to a file or a pipe (CI,
Slurm, ``reproduce.log``) every redraw is another line of output, so there it redraws at
most every :data:`LOG_INTERVAL_S` seconds, and postfix updates never force a redraw.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator, MutableMapping
from contextlib import contextmanager
from typing import Any, TextIO

from tqdm.auto import tqdm

from napas_gpt.timing import timed

__all__ = ["LOG_INTERVAL_S", "StageLog", "progress_bar"]

#: Seconds between redraws when the output is not a terminal.
LOG_INTERVAL_S = 10.0


def _interactive(stream: TextIO) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


def progress_bar(
    iterable: Iterable[Any], *, desc: str, enabled: bool = True, file: TextIO | None = None
) -> tqdm:
    """A tqdm bar over ``iterable`` (to ``file``, default stderr); ``enabled=False``: silent."""
    stream = sys.stderr if file is None else file
    interval = 1.0 if _interactive(stream) else LOG_INTERVAL_S
    return tqdm(
        iterable,
        desc=desc,
        disable=not enabled,
        leave=False,
        file=stream,
        mininterval=interval,
        maxinterval=max(interval, 10.0),
    )


class StageLog:
    """One line per stage of a long job whose stages are not loops (no bar to draw):
    ``diagnose [2/6] attribution ...`` when a stage starts and ``... 12.3 s`` when it ends,
    so a run on a long log shows where it is instead of going silent for minutes.

    Lines go to ``file`` (default stderr), flushed; ``enabled=False``: silent.
    """

    def __init__(
        self, job: str, total: int, *, enabled: bool = True, file: TextIO | None = None
    ) -> None:
        self.job, self.total, self.enabled = job, int(total), bool(enabled)
        self.file = file
        self.done = 0

    def _print(self, text: str) -> None:
        stream = sys.stderr if self.file is None else self.file
        print(text, file=stream, flush=True)

    @contextmanager
    def stage(
        self, name: str, record: MutableMapping[str, float] | None = None, key: str = ""
    ) -> Iterator[None]:
        """Report the stage ``name`` around the block; its wall-clock seconds also go to
        ``record[key]`` (as :func:`napas_gpt.timing.timed`, also on error)."""
        self.done += 1
        prefix = f"{self.job} [{self.done}/{self.total}] {name}"
        if self.enabled:
            self._print(f"{prefix} ...")
        seconds: dict[str, float] = {}
        try:
            with timed(seconds, "s"):
                yield
        finally:
            if record is not None:
                record[key or name] = seconds["s"]
            if self.enabled:
                self._print(f"{prefix} {seconds['s']:.1f} s")
