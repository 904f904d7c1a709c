"""Small operators on sampled signals, shared by the twin, the simulator and the gap.

One home each, so that the generating model (twin), the engine (sim) and the fitting
bases (gap) cannot drift apart:

* :func:`mask_to_runs`: the half-open index runs ``[start, stop)`` of a boolean mask, and
  :func:`runs_to_mask` its inverse;
* :func:`fractional_delay`: a signal delayed by a fractional number of samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

__all__ = ["fractional_delay", "mask_to_runs", "runs_to_mask"]

Signal = TypeVar("Signal", np.ndarray, torch.Tensor)


def mask_to_runs(mask: ArrayLike, min_length: int = 1) -> list[tuple[int, int]]:
    """Half-open runs ``[start, stop)`` of consecutive true samples, at least ``min_length`` long."""
    edges = np.diff(np.r_[0, np.asarray(mask, dtype=bool).astype(np.int8), 0])
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a >= min_length]


def runs_to_mask(runs: Sequence[tuple[int, int]], n: int) -> NDArray[np.bool_]:
    """Boolean mask (n,) that is true on the half-open ``runs`` (the inverse of
    :func:`mask_to_runs`)."""
    mask = np.zeros(n, dtype=bool)
    for a, b in runs:
        mask[int(a) : int(b)] = True
    return mask


def fractional_delay(x: Signal, delay_samples: float, dim: int = 0) -> Signal:
    r"""``x`` delayed by ``d = n + f`` samples (integer ``n``, ``0 <= f < 1``) along ``dim``.

    .. math:: y[k] = (1 - f)\, x[k - n] + f\, x[k - n - 1]

    Exact for whole-sample delays; for fractional ones it applies the same impulse per
    sample as the exactly delayed zero-order-hold signal. Before the first sample the
    first sample is held (the stage rested before the record started). Works on numpy
    arrays and on torch tensors (differentiable in ``x``, not in ``d``).
    """
    d = float(delay_samples)
    if not (math.isfinite(d) and d >= 0.0):
        raise ValueError(f"fractional_delay: delay must be finite and >= 0 samples, got {d}")
    whole = int(math.floor(d))
    fraction = d - whole
    n = x.shape[dim]
    k = np.arange(n)
    late_index = np.clip(k - whole, 0, n - 1)
    later_index = np.clip(k - whole - 1, 0, n - 1)
    if isinstance(x, torch.Tensor):
        late = x.index_select(dim, torch.as_tensor(late_index, device=x.device))
        later = x.index_select(dim, torch.as_tensor(later_index, device=x.device))
    else:
        late = np.take(x, late_index, axis=dim)
        later = np.take(x, later_index, axis=dim)
    return (1.0 - fraction) * late + fraction * later
