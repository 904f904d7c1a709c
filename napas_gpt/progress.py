"""Progress bars that suit both a terminal and a log file.

On a terminal a bar redraws at most once a second. Written to a file or a pipe (CI,
Slurm, ``reproduce.log``) every redraw is another line of output, so there it redraws at
most every :data:`LOG_INTERVAL_S` seconds, and postfix updates never force a redraw.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any, TextIO

from tqdm.auto import tqdm

__all__ = ["LOG_INTERVAL_S", "progress_bar"]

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
