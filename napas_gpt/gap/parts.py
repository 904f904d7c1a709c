r"""Stage 1 of the diagnosis: each log against the nominal re-simulation, and the parts.

The real log's gap (or a second, held-out log's) is cut into the *training* part the
candidates are fitted on, the *held-out* part that ranks and selects them, and the *test*
part (alternating blocks of the held-out part) that every reported figure comes from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.data.signals import mask_to_runs
from napas_gpt.errors import NapasError, nonnegative_number, positive_number
from napas_gpt.gap.config import GapConfig, SplitSection
from napas_gpt.gap.equivalent_force import Gap, compute_gap
from napas_gpt.gap.fit import PartData
from napas_gpt.gap.localize import (
    derive_phases,
)
from napas_gpt.gap.signals import Signals, signals_from_log
from napas_gpt.gap.sim_model import SimModel, resimulate

#: Fewest samples of a valid segment (the shortest Welch window of the noise floor).
MIN_SEGMENT_SAMPLES = 64

__all__ = [
    "LogPart",
    "MIN_SEGMENT_SAMPLES",
    "Parts",
    "alternate_runs",
    "replay_parts",
    "split_mask",
]


def _split_index(phase: NDArray[np.int8], fraction: float) -> int:
    """Sample to cut a single log at: the standstill sample nearest the nominal split."""
    n = len(phase)
    nominal = int(round((1.0 - fraction) * n))
    still = np.nonzero(phase == 0)[0]
    if still.size == 0:
        return nominal
    i = int(still[np.argmin(np.abs(still - nominal))])
    # Keep both parts substantial: a standstill far from the nominal cut is not used.
    return i if abs(i - nominal) < 0.15 * n else nominal


def split_mask(
    phase: NDArray[np.int8], fs: float, cfg: SplitSection
) -> tuple[NDArray[np.bool_], dict[str, Any]]:
    """Training-sample mask of a single log held out against itself (``split`` config).

    ``blocks`` (default): consecutive blocks of ``block_s`` seconds, two of every five
    held out (40 %), so both parts see every move and region of the path -- a static
    map fitted on one straight move cannot predict another one. ``tail``: the last
    ``heldout_fraction`` of the log, cut at a standstill (the strictest test, but the
    training part must then cover the held-out part's motions).
    """
    n = len(phase)
    mask = np.ones(n, dtype=bool)
    if cfg.mode == "tail":
        fraction = positive_number(cfg.heldout_fraction, "heldout_fraction", "gap.split")
        if fraction >= 1.0:
            raise NapasError(
                f"gap.split: heldout_fraction must be between 0 and 1, got {cfg.heldout_fraction}"
            )
        cut = _split_index(phase, fraction)
        mask[cut:] = False
        return mask, {"mode": "tail", "cut_sample": cut, "cut_time_s": cut / fs}
    if cfg.mode != "blocks":
        raise NapasError(f"gap.split.mode must be 'blocks' or 'tail', got {cfg.mode!r}")
    block = max(int(round(positive_number(cfg.block_s, "block_s [s]", "gap.split") * fs)), 1)
    index = np.arange(n) // block
    mask = ~np.isin(index % 5, (1, 3))
    return mask, {"mode": "blocks", "block_s": block / fs, "heldout_blocks": "2 of every 5"}


# --------------------------------------------------------------------------------------
# Stage 1: re-simulations and gaps
# --------------------------------------------------------------------------------------


@dataclass
class LogPart:
    """One log with its signals, gap (against the nominal re-simulation) and phases."""

    log: ClosedLoopLog
    signals: Signals
    gap: Gap
    phase: NDArray[np.int8]


@dataclass
class Parts:
    """The real and held-out logs, and the training / held-out parts fitted on."""

    real: LogPart
    held: LogPart
    train: PartData
    heldout: PartData
    split: dict[str, Any]
    min_segment: int
    heldout_given: bool
    #: The part every reported figure comes from (``heldout`` itself without a test split).
    test: PartData | None = None


def _same_samples(a: ClosedLoopLog, b: ClosedLoopLog) -> bool:
    """The same measurements (position and feedback force), so no independent test at all."""
    return a.q.shape == b.q.shape and all(
        np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True) for k in ("q", "f_fb")
    )


def _log_part(log: ClosedLoopLog, model: SimModel, cfg: GapConfig) -> LogPart:
    signals = signals_from_log(log, model.masses, cfg.sim.pose_lowpass_hz)
    gap = compute_gap(log, resimulate(log, model, (), signals), model.masses)
    return LogPart(log, signals, gap, derive_phases(signals, float(cfg.localize.settling_time)))


def replay_parts(
    real_log: ClosedLoopLog,
    heldout_log: ClosedLoopLog | None,
    model: SimModel,
    cfg: GapConfig,
) -> Parts:
    """Gaps of the logs against the nominal model, and the training / held-out parts."""
    if heldout_log is not None and _same_samples(real_log, heldout_log):
        raise NapasError(
            f"heldout {heldout_log.source}: holds the same samples as the real log "
            f"{real_log.source}; a held-out log must be another flight (leave heldout out "
            "to hold out a part of the real log)"
        )
    fs = real_log.sample_rate
    min_seg = max(int(round(float(cfg.min_segment_s) * fs)), MIN_SEGMENT_SAMPLES)
    real = _log_part(real_log, model, cfg)
    if heldout_log is None:
        train_mask, split = split_mask(real.phase, fs, cfg.split)
        held = real
        train_runs = mask_to_runs(real.gap.valid & train_mask, min_seg)
        held_runs = mask_to_runs(real.gap.valid & ~train_mask, min_seg)
    else:
        held = _log_part(heldout_log, model, cfg)
        train_runs = mask_to_runs(real.gap.valid, min_seg)
        held_runs = mask_to_runs(held.gap.valid, min_seg)
        split = {"mode": "second log", "heldout_source": heldout_log.source}
    test_runs: list[tuple[int, int]] = []
    test_block = nonnegative_number(cfg.split.test_block_s, "test_block_s [s]", "gap.split")
    if test_block > 0:
        rank_runs, test_runs = alternate_runs(held_runs, int(round(test_block * fs)), min_seg)
        shortest = min(sum(b - a for a, b in r) for r in (rank_runs, test_runs))
        if shortest >= 4 * min_seg:
            held_runs = rank_runs
            split["test"] = f"held-out part in alternating {test_block:g} s blocks: rank / test"
        else:
            test_runs = []
            split["test"] = (
                "held-out part too short to cut into rank and test parts: the reported "
                "figures are on the data that ranked the effects"
            )
    train = PartData("train", real.signals, real.gap.force, train_runs)
    heldout = PartData("heldout", held.signals, held.gap.force, held_runs)
    test = PartData("test", held.signals, held.gap.force, test_runs) if test_runs else heldout
    for part in (train, heldout, test):
        if part.n < 4 * min_seg:
            raise NapasError(
                f"diagnose: the {part.name} part has only {part.n} valid samples "
                f"(need >= {4 * min_seg}); give a longer log or a held-out log"
            )
    return Parts(real, held, train, heldout, split, min_seg, heldout_log is not None, test)


def alternate_runs(
    runs: list[tuple[int, int]], block: int, min_samples: int
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Cut ``runs`` into consecutive ``block``-sample pieces dealt alternately to two parts
    (pieces shorter than ``min_samples`` are dropped)."""
    first: list[tuple[int, int]] = []
    second: list[tuple[int, int]] = []
    k = 0
    for a, b in runs:
        for start in range(a, b, max(block, 1)):
            end = min(start + block, b)
            if end - start >= min_samples:
                (first if k % 2 == 0 else second).append((start, end))
                k += 1
    return first, second
