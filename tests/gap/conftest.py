"""Fixtures of the gap-diagnosis tests: short twin logs from the benchmark's case maker."""

from __future__ import annotations

import pytest
from gap_helpers import load_bench

from napas_gpt.sim.control import design_controller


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


@pytest.fixture(scope="session")
def controller():
    return design_controller()
