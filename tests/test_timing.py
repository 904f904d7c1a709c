"""``napas_gpt.timing.timed``: stage times land in the record, also when the stage fails."""

from __future__ import annotations

import time

import pytest

from napas_gpt.timing import timed


def test_timed_records_the_blocks_wall_time() -> None:
    record: dict[str, float] = {"earlier": 1.0}
    with timed(record, "stage_s"):
        time.sleep(0.05)
    assert list(record) == ["earlier", "stage_s"]
    assert 0.05 <= record["stage_s"] < 1.0


def test_timed_records_and_reraises_on_error() -> None:
    record: dict[str, float] = {}
    with pytest.raises(ValueError, match="boom"), timed(record, "failed_s"):
        raise ValueError("boom")
    assert record["failed_s"] >= 0.0
