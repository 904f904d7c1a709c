"""The torch intra-op thread count for a block of work, restored afterwards.

Small batched products (200 x 200 Cholesky factorisations, the loop's per-axis filters) run
faster on one thread than on two that wait on each other; a config may also cap the count.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from napas_gpt.errors import whole_number

__all__ = ["torch_threads"]


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Run with ``count`` torch intra-op threads (0: unchanged), restoring the setting.
    A negative or fractional count is a one-line NapasError."""
    count = whole_number(count, "threads", "the thread count")
    previous = torch.get_num_threads()
    if count > 0:
        torch.set_num_threads(int(count))
    try:
        yield
    finally:
        torch.set_num_threads(previous)
