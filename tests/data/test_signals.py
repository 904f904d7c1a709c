"""napas_gpt.data.signals: the mask <-> runs pair."""

import numpy as np

from napas_gpt.data.signals import mask_to_runs, runs_to_mask


def test_runs_to_mask_inverts_mask_to_runs():
    mask = np.zeros(50, dtype=bool)
    mask[3:9] = mask[20:21] = mask[40:] = True
    runs = mask_to_runs(mask)
    assert runs == [(3, 9), (20, 21), (40, 50)]
    assert np.array_equal(runs_to_mask(runs, 50), mask)


def test_runs_shorter_than_the_minimum_are_dropped():
    mask = np.zeros(20, dtype=bool)
    mask[2:3] = mask[10:15] = True
    assert mask_to_runs(mask, min_length=2) == [(10, 15)]
    assert not runs_to_mask([], 5).any()
