"""Tests of napas_gpt.export.c_export: the generated C99 source, its build and ctypes wrapper.

Parity with the numpy oracle is asserted normwise (see ``test_spec.py``'s module docstring).
"""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from spec_helpers import (
    CC,
    _check_ood,
    assert_parity,
    in_domain_inputs,
    make_spec,
    needs_cc,
)

import napas_gpt
from napas_gpt.data.dataset import INPUT_NAMES
from napas_gpt.errors import NapasError
from napas_gpt.export import (
    CPredictor,
    compile_c_predictor,
    load_predictor,
    reference_predict,
    write_c_predictor,
)

#: case -> (kernel, M, seed, with a variance matrix, C name); GOLDEN_SHA256: file -> sha256
#: of the generated text with every floating-point literal rounded to 10 significant digits
#: (:func:`_canonical`). The numbers come through BLAS and vectorised math, whose last bits
#: differ between CPUs (another MKL code path); the text around them must not change at all
#: (a change of the generated C is then a deliberate one).
GOLDEN_CASES: dict[str, tuple[str, int, int, bool, str]] = {
    "rbf_m11": ("rbf", 11, 0, False, "napas_ff"),
    "linear_rbf_m16_var": ("linear_rbf", 16, 1, True, "napas_ff"),
    "periodic_m11": ("linear_rbf_periodic", 11, 2, False, "napas_ff"),
    "periodic_m13_var": ("linear_rbf_periodic", 13, 3, True, "my_ff"),
}
GOLDEN_SHA256 = {
    "rbf_m11.h": "1a483d012c677c869bb4a78988572e2216cc0ebdd3fe1d04fe85b05adea3a389",
    "rbf_m11.c": "fc7da4e112c92a802bf980a9a795bb4d2d6541581b895a8b88476d1618229611",
    "linear_rbf_m16_var.h": "07eb1da996c74aa4df44693e4bcdd8cc34c0a348ccbf28ead23134e7e6137185",
    "linear_rbf_m16_var.c": "0291761a13fe2f87676316d2ef3b16c6d1ad72a674943231440548c8dc5ffb05",
    "periodic_m11.h": "971b8bf6fae5808fdb1204bb7ff5fea28775e0788ec0d66cd6678479277cb0d6",
    "periodic_m11.c": "d8a7f5d8de9021a72890d10157365ec71b4cbd26317d767ae488ab0ae6bdef54",
    "periodic_m13_var.h": "5af5c2f37a5a748e1965a2151dae5f3a4191c0f7d4fae4f559c4fc8aa69fa81e",
    "periodic_m13_var.c": "c89e27ce64dd8ce314b5fbf50d2c4178b3b852f3314a21d475bef935c46a928c",
}


@pytest.mark.parametrize("case", sorted(GOLDEN_CASES))
def test_generated_c_is_byte_identical_to_the_golden_files(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every kernel, with and without a variance matrix, M % 8 != 0 and == 0, another name."""
    kernel, m, seed, variance, name = GOLDEN_CASES[case]
    # The header comment and meta.json carry the exporter version: pin the golden one.
    monkeypatch.setattr(napas_gpt, "__version__", "0.1.0")
    spec = make_spec(kernel, m=m, seed=seed, variance=variance)
    for path in write_c_predictor(spec, tmp_path, name=name):
        digest = GOLDEN_SHA256[f"{case}{path.suffix}"]
        text = _canonical(path.read_text())
        assert hashlib.sha256(text.encode()).hexdigest() == digest, f"{path.name} changed"


_FLOAT = re.compile(r"(?<![\w.])[-+]?\d+\.\d*(?:[eE][-+]?\d+)?")


def _canonical(text: str) -> str:
    """``text`` with every float literal printed as ``%.9e`` (10 significant digits)."""
    return _FLOAT.sub(lambda m: f"{float(m.group(0)):.9e}", text)


def test_canonical_text_keeps_the_structure() -> None:
    """Rounding the literals keeps every other character (a changed template still shows)."""
    assert _canonical("x = 1.2345678901234567e-01f; n = 16;") == "x = 1.234567890e-01f; n = 16;"
    assert _canonical("a[3] = -0.5;") == "a[3] = -5.000000000e-01;"
    assert _canonical("v1.2") == "v1.2"


# ---------------------------------------------------------------------- parity
@needs_cc
def test_parity_c(case: dict[str, Any]) -> None:
    h_path, c_path = write_c_predictor(case["spec"], case["dir"])
    assert h_path.name == "napas_ff.h" and c_path.name == "napas_ff.c"
    src = c_path.read_text()
    includes = [ln for ln in src.splitlines() if ln.startswith("#include")]
    assert includes == ["#include <math.h>", '#include "napas_ff.h"']
    lib = compile_c_predictor(c_path, case["dir"] / f"napas_ff_{case['kernel']}.so")
    cp = CPredictor(lib)
    assert_parity(cp.predict_batch(case["w"]), case["y_ref"])
    single = np.array([cp.predict(row) for row in case["w"][:50]])
    np.testing.assert_array_equal(single, cp.predict_batch(case["w"][:50]))
    assert cp.meta["kernel"] == case["kernel"]
    # strict warnings: the generated C is clean C99
    proc = subprocess.run(
        [CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-c", str(c_path), "-o", os.devnull],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


def _openmp_build(c_path: Path, out: Path) -> Path | None:
    """Build with -fopenmp, or None where the compiler has no OpenMP (e.g. plain clang)."""
    try:
        return compile_c_predictor(c_path, out, extra_flags=["-fopenmp"])
    except NapasError:
        return None


@needs_cc
def test_c_openmp_batch_matches_single_calls(tmp_path: Path) -> None:
    """With -fopenmp the batch rows run on several threads, each bitwise a single call."""
    spec = make_spec("linear_rbf_periodic", seed=3)
    _, c_path = write_c_predictor(spec, tmp_path)
    lib = _openmp_build(c_path, tmp_path / "napas_ff_omp.so")
    if lib is None:
        pytest.skip(f"{CC} cannot build with -fopenmp")
    w = in_domain_inputs(3000, seed=4)  # above NFF_OMP_MIN_ROWS: the parallel branch
    w[7, 2] = np.nan  # a bad row inside one thread's share stays local to that row
    env = {**os.environ, "OMP_NUM_THREADS": "3"}
    code = (
        "import sys, numpy as np\n"
        "from napas_gpt.export import CPredictor\n"
        "cp = CPredictor(sys.argv[1]); w = np.load(sys.argv[2])\n"
        "y, ood = cp.predict_checked_batch(w)\n"
        "single = np.array([cp.predict(r) for r in w])\n"
        "np.save(sys.argv[3], np.stack([cp.predict_batch(w), single, y, ood]))\n"
    )
    np.save(tmp_path / "w.npy", w)
    proc = subprocess.run(
        [sys.executable, "-c", code, str(lib), str(tmp_path / "w.npy"), str(tmp_path / "y.npy")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    batch, single, checked, ood = np.load(tmp_path / "y.npy")
    np.testing.assert_array_equal(batch, single)
    np.testing.assert_array_equal(checked, single)
    assert batch[7] == 0.0 and ood[7] == 1.0 and ood.sum() == 1.0
    keep = np.ones(len(w), dtype=bool)
    keep[7] = False
    assert_parity(batch[keep], reference_predict(spec, w[keep]))
    proc = subprocess.run(
        [CC, "-std=c99", "-O2", "-fopenmp", "-Wall", "-Wextra", "-Werror", "-c", str(c_path)]
        + ["-o", os.devnull],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


@needs_cc
def test_c_constants_round_trip(tmp_path: Path) -> None:
    """Every weight appears verbatim as a %.17g literal (round-trip exact)."""
    spec = make_spec("rbf", m=30)
    _, c_path = write_c_predictor(spec, tmp_path)
    src = c_path.read_text()
    block = src.split("nff_weights[NFF_M] = {", 1)[1].split("};", 1)[0]
    values = np.array([float(x) for x in block.replace("\n", " ").split(",")])
    np.testing.assert_array_equal(values, spec.weights)


@needs_cc
def test_ood_and_clamp_c(ood_case: dict[str, Any]) -> None:
    _, c_path = write_c_predictor(ood_case["spec"], ood_case["dir"])
    cp = CPredictor(compile_c_predictor(c_path, ood_case["dir"] / "ood.so"))
    y, ood = cp.predict_checked_batch(ood_case["w"])
    _check_ood(y, ood, ood_case)
    np.testing.assert_array_equal(cp.predict_batch(ood_case["w"]), y)
    flags = [cp.out_of_domain(row) for row in ood_case["w"]]
    np.testing.assert_array_equal(flags, ood_case["ood"])


@needs_cc
def test_wrong_input_width_c(tmp_path: Path) -> None:
    _, c_path = write_c_predictor(make_spec("rbf", m=10), tmp_path)
    cp = CPredictor(compile_c_predictor(c_path, tmp_path / "w.so"))
    with pytest.raises(NapasError, match="expects 8 inputs"):
        cp.predict([0.0] * 7)
    with pytest.raises(NapasError, match=r"shape \(B, 8\)"):
        cp.predict_batch(np.zeros((2, 9)))


@needs_cc
def test_load_predictor_c_and_header_metadata(tmp_path: Path) -> None:
    spec = make_spec("linear_rbf_periodic", m=20)
    h_path, c_path = write_c_predictor(spec, tmp_path)
    header = h_path.read_text()
    for text in [
        "#define NAPAS_FF_FORMAT_VERSION 1",
        '#define NAPAS_FF_KERNEL "linear_rbf_periodic"',
        '#define NAPAS_FF_DATASET_SHA256 "' + "ab" * 32 + '"',
        '#define NAPAS_FF_PACKAGE_VERSION "0.1.0"',
        "double napas_ff_predict(const double w[8]);",
        "int napas_ff_out_of_domain(const double w[8]);",
        "void napas_ff_predict_batch(const double *w, long n, double *out);",
        "w[5] chi_M_C   [rad]",
        "Standardisation: z = (w - mean) / scale",
        '"period": 0.027',
    ]:
        assert text in header, text
    loaded = load_predictor(compile_c_predictor(c_path, tmp_path / "napas_ff.so"))
    assert loaded.kind == "c" and loaded.meta["input_names"] == list(INPUT_NAMES)
    w = in_domain_inputs(32)
    assert_parity(loaded.predict(w), reference_predict(spec, w))
