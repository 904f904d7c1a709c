"""Wall-clock time of named stages, recorded into a dict [s].

Long jobs (the gap diagnosis, the main job) report where their time went, stage by stage,
so a user can see which part to shrink; a context manager keeps the stage's code free of
bookkeeping.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, MutableMapping

__all__ = ["timed"]


@contextlib.contextmanager
def timed(record: MutableMapping[str, float], key: str) -> Iterator[None]:
    """Store the wall-clock seconds the block takes in ``record[key]`` (also on error)."""
    start = time.perf_counter()
    try:
        yield
    finally:
        record[key] = time.perf_counter() - start
