"""Fixtures of the gap-diagnosis tests: short twin logs from the benchmark's case maker."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import load_bench

from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap import diagnose


@pytest.fixture(scope="session")
def bench():
    return load_bench()


_CASES: dict[str, object] = {}


@pytest.fixture(scope="session")
def quick_case(bench):
    """``quick_case(name)``: the two ~4 s logs of a benchmark case (cached per session)."""

    def get(name: str):
        if name not in _CASES:
            _CASES[name] = bench.make_case(name, quick=True, seed=1)
        return _CASES[name]

    return get


def _with_dropout(log: ClosedLoopLog, start: int, stop: int) -> ClosedLoopLog:
    q = log.q.copy()
    q[start:stop] = np.nan
    f_fb = log.f_fb.copy()
    f_fb[start + 50 : stop - 50, 2] = np.nan
    return ClosedLoopLog(log.t, log.ref, q, log.q_cm, f_fb, log.f_ff, dict(log.meta), log.source)


@pytest.fixture(scope="session")
def ripple_report(quick_case):
    """The diagnosis of the withheld magnet ripple, with a dropout in the training log."""
    case = quick_case("magnet_pitch_ripple")
    train = _with_dropout(case.train, 3000, 3400)
    return diagnose(train, case.heldout, static_model=case.learned)
