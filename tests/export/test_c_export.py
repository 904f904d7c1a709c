"""Tests of napas_gpt.export.c_export: the generated C99 source, its build and ctypes wrapper.

Parity with the numpy oracle is asserted normwise (see ``test_spec.py``'s module docstring).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from test_export import make_spec

import napas_gpt
from napas_gpt.export import write_c_predictor

GOLDEN = Path(__file__).parent / "fixtures" / "c_golden"
#: fixture folder -> (make_spec arguments, C name). The files were generated once from the
#: f-string generator that preceded the template files; the templates must reproduce them.
GOLDEN_CASES: dict[str, tuple[dict, str]] = {
    "rbf_m11": ({"kernel": "rbf", "m": 11, "seed": 0}, "napas_ff"),
    "linear_rbf_m16_var": (
        {"kernel": "linear_rbf", "m": 16, "seed": 1, "variance": True},
        "napas_ff",
    ),
    "periodic_m11": ({"kernel": "linear_rbf_periodic", "m": 11, "seed": 2}, "napas_ff"),
    "periodic_m13_var": (
        {"kernel": "linear_rbf_periodic", "m": 13, "seed": 3, "variance": True},
        "my_ff",
    ),
}


@pytest.mark.parametrize("case", sorted(GOLDEN_CASES))
def test_generated_c_is_byte_identical_to_the_golden_files(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every kernel, with and without a variance matrix, M % 8 != 0 and == 0, another name."""
    kwargs, name = GOLDEN_CASES[case]
    kwargs = dict(kwargs)
    # The header comment and meta.json carry the exporter version: pin the fixtures' one.
    monkeypatch.setattr(napas_gpt, "__version__", "0.1.0")
    spec = make_spec(kwargs.pop("kernel"), **kwargs)
    h_path, c_path = write_c_predictor(spec, tmp_path, name=name)
    for path in (h_path, c_path):
        golden = GOLDEN / case / path.name
        assert path.read_bytes() == golden.read_bytes(), f"{path.name} differs from {golden}"
