"""napas_gpt.gap.parts: how a log is cut into the training, held-out and test parts (the
block and tail splits of one log, the alternating test blocks)."""

from __future__ import annotations

import numpy as np
import pytest

from napas_gpt.errors import NapasError
from napas_gpt.gap.config import SplitSection
from napas_gpt.gap.parts import alternate_runs, split_mask

FS = 1000.0


def test_blocks_hold_out_two_of_every_five():
    mask, info = split_mask(np.ones(5000, dtype=np.int8), FS, SplitSection(block_s=0.5))
    assert info["mode"] == "blocks" and info["block_s"] == 0.5
    blocks = mask.reshape(10, 500)
    assert np.all(blocks.all(axis=1) | ~blocks.any(axis=1))  # whole blocks only
    assert list(blocks[:, 0]) == [True, False, True, False, True] * 2
    assert mask.mean() == pytest.approx(0.6)


def test_tail_is_cut_at_the_standstill_nearest_the_nominal_split():
    phase = np.ones(1000, dtype=np.int8)
    phase[570:590] = 0  # a dwell near 60 % of the log
    mask, info = split_mask(phase, FS, SplitSection(mode="tail", heldout_fraction=0.4))
    assert info["cut_sample"] == 589  # the dwell sample nearest the nominal 600
    assert mask[: info["cut_sample"]].all() and not mask[info["cut_sample"] :].any()
    phase[:] = 1
    phase[100] = 0  # a standstill far from the nominal cut is not used
    mask, info = split_mask(phase, FS, SplitSection(mode="tail", heldout_fraction=0.4))
    assert info["cut_sample"] == 600


def test_an_unknown_split_mode_is_one_line():
    with pytest.raises(NapasError, match="gap.split.mode must be 'blocks' or 'tail'"):
        split_mask(np.ones(10, dtype=np.int8), FS, SplitSection(mode="half"))


def test_alternate_runs_deal_blocks_and_drop_short_pieces():
    first, second = alternate_runs([(0, 250), (300, 420)], block=100, min_samples=30)
    # 100-sample pieces dealt in turn; the 20-sample end of the second run is dropped.
    assert first == [(0, 100), (200, 250)] and second == [(100, 200), (300, 400)]
    first, second = alternate_runs([(0, 250)], block=100, min_samples=60)
    assert first == [(0, 100)] and second == [(100, 200)]  # the 50-sample tail is dropped


@pytest.mark.parametrize(
    ("split", "expect"),
    [
        (SplitSection(mode="tail", heldout_fraction=1.5), "heldout_fraction must be between 0"),
        (SplitSection(mode="tail", heldout_fraction=-0.2), "heldout_fraction must be positive"),
        (SplitSection(block_s=-1.0), "block_s \\[s\\] must be positive"),
    ],
)
def test_a_split_setting_out_of_range_is_one_line_naming_it(split, expect):
    """A fraction of 1.5 wrapped round to hold out 50 % silently; a negative one or a
    negative block blamed the log's length."""
    with pytest.raises(NapasError, match="^gap.split: " + expect):
        split_mask(np.ones(100, dtype=np.int8), FS, split)


def test_a_heldout_log_with_the_real_logs_samples_is_refused(quick_case):
    """The same flight as held-out data would make every 'held-out' figure in-sample."""
    from napas_gpt.gap.parts import replay_parts

    case = quick_case("eddy_damping")
    real = case.train
    with pytest.raises(NapasError, match="holds the same samples as the real log"):
        replay_parts(real, real, None, None)  # type: ignore[arg-type]
