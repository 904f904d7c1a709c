"""Paper-size checks behind the ``slow`` marker (``pytest -m slow``): minutes, not seconds."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(script: str, *args: str, timeout: int) -> list[str]:
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.strip().splitlines()


def test_gap_benchmark_attributes_every_library_case():
    lines = _run("bench_gap.py", "--quick", timeout=1200)
    assert lines[-1] == "attribution accuracy: 1.000"


def test_closed_loop_engine_agrees_with_python_control():
    lines = _run("bench_sim.py", "--repeats", "1", timeout=600)
    assert lines[-1].startswith("ratio ours/python-control: ")
    mismatch = next(line for line in lines if "max rel. difference" in line)
    assert float(mismatch.rsplit(" ", 1)[-1]) < 1e-8  # the same loop, to rounding
