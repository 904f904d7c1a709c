"""Tests of napas_gpt.export: spec, eager / TorchScript / torch.export / C predictors.

Parity criterion: for a batch of 10k in-domain inputs, every exported predictor must
satisfy ``max_b |y_b - y_ref_b| <= 1e-10 * max_b |y_ref_b|`` against the literal numpy
oracle :func:`reference_predict`. The error is normalised by the output range (an
infinity-norm relative error) rather than per sample, because the F_z prediction crosses
zero: a per-sample relative error is meaningless at a zero crossing, while an error of
1e-10 of the force range is what matters for a feedforward.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.export import (
    INPUT_NAMES,
    KERNELS,
    CPredictor,
    GPMeanPredictor,
    PredictorSpec,
    compile_c_predictor,
    find_c_compiler,
    load_predictor,
    load_spec,
    load_torch_export,
    load_torchscript,
    reference_kernel,
    reference_out_of_domain,
    reference_predict,
    reference_std,
    save_spec,
    save_torch_export,
    save_torchscript,
    training_domain,
    write_c_predictor,
)

RTOL = 1e-10
N_TEST = 10_000
SCALE = np.array([0.026, 0.026, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
MEAN = np.array([0.012, -0.021, 1e-4, -2e-4, 1.5e-3, 1e-5, -1e-5, 2e-5])
CC = find_c_compiler()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc/gcc/clang) on PATH")


def make_spec(
    kernel: str,
    *,
    m: int = 200,
    seed: int = 0,
    variance: bool = False,
    clamp: float = 1e6,
    **overrides: Any,
) -> PredictorSpec:
    """A random but realistic spec: standardised Z ~ N(0,1), lengthscales 0.2-2, p = 27 mm."""
    rng = np.random.default_rng(seed)
    kw: dict[str, Any] = dict(
        kernel=kernel,
        input_mean=MEAN,
        input_scale=SCALE,
        output_mean=0.3,
        inducing=rng.standard_normal((m, 8)),
        weights=rng.standard_normal(m),
        outputscale=1.7,
        rbf_lengthscale=rng.uniform(0.2, 2.0, 8),
        domain_low=MEAN - 3.0 * SCALE,
        domain_high=MEAN + 3.0 * SCALE,
        clamp=clamp,
        metadata={
            "package_version": "0.1.0",
            "dataset_sha256": "ab" * 32,
            "model": "sr",
            "created": "2024-01-01T00:00:00Z",
            "hyperparameters": {"noise_variance": 0.01},
        },
    )
    if kernel == "linear_rbf_periodic":
        kw.update(period=0.027, periodic_lengthscale=0.7)
    if kernel != "rbf":
        kw.update(linear_variance=[0.3, 0.5], linear_offset=[0.1, -0.2])
    if variance:
        a = rng.standard_normal((m, m)) / m
        kw.update(variance_matrix=a @ a.T, std_threshold=1.0)
    kw.update(overrides)
    return PredictorSpec(**kw)


def in_domain_inputs(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return MEAN + rng.uniform(-2.5, 2.5, (n, 8)) * SCALE


def assert_parity(y: Any, y_ref: np.ndarray) -> None:
    y = np.asarray(y, dtype=np.float64)
    assert y.shape == y_ref.shape
    err = np.max(np.abs(y - y_ref)) / np.max(np.abs(y_ref))
    assert err <= RTOL, f"normwise relative error {err:.3e} > {RTOL}"


@pytest.fixture(scope="module", params=KERNELS)
def case(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """Spec (M=200), 10k inputs and oracle output, once per kernel."""
    spec = make_spec(request.param, seed=KERNELS.index(request.param))
    w = in_domain_inputs(N_TEST)
    return {
        "kernel": request.param,
        "spec": spec,
        "w": w,
        "y_ref": reference_predict(spec, w),
        "dir": tmp_path_factory.mktemp(request.param),
    }


# ---------------------------------------------------------------------- oracle and spec
def test_reference_matches_physical_eq9() -> None:
    """The oracle equals eq. 9 written in physical units (periodic term on w - w')."""
    spec = make_spec("linear_rbf_periodic", m=5)
    w = in_domain_inputs(3)
    wi = spec.input_mean + spec.inducing * spec.input_scale  # inducing points, physical
    lam_phys = spec.rbf_lengthscale * spec.input_scale
    for b in range(3):
        for j in range(5):
            d = w[b] - wi[j]
            expo = -np.sum(d**2 / (2 * lam_phys**2))
            expo -= np.sum(np.sin(np.pi * d / spec.period) ** 2) / (
                2 * spec.periodic_lengthscale**2
            )
            k = spec.outputscale * np.exp(expo)
            for i, v in enumerate((0, 1)):
                zc = (w[b, v] - spec.input_mean[v]) / spec.input_scale[v] - spec.linear_offset[i]
                zc2 = spec.inducing[j, v] - spec.linear_offset[i]
                k += spec.linear_variance[i] * zc * zc2
            assert reference_kernel(spec, w[b : b + 1])[0, j] == pytest.approx(k, rel=1e-12)


def test_spec_roundtrip_weights_only(tmp_path: Path) -> None:
    spec = make_spec("linear_rbf_periodic", m=20, variance=True)
    path = save_spec(spec, tmp_path / "spec.pt")
    raw = torch.load(path, weights_only=True)
    assert raw["kernel"] == "linear_rbf_periodic" and raw["inducing"].dtype == torch.float64
    back = load_spec(path)
    for name in ("inducing", "weights", "variance_matrix", "input_scale", "linear_offset"):
        np.testing.assert_array_equal(getattr(back, name), getattr(spec, name))
    assert back.period == spec.period and back.metadata == spec.metadata
    assert not list(tmp_path.glob(".spec.pt.*")), "atomic write left a temp file"


@pytest.mark.parametrize(
    "field", ["weights", "inducing", "rbf_lengthscale", "input_mean", "outputscale", "period"]
)
def test_nan_spec_rejected(field: str) -> None:
    spec = make_spec("linear_rbf_periodic", m=10)
    value = getattr(spec, field)
    if isinstance(value, np.ndarray):
        value = value.copy()
        value.flat[0] = np.nan
    else:
        value = float("nan")
    with pytest.raises(NapasError, match=f"predictor spec has NaN in {field}"):
        make_spec("linear_rbf_periodic", m=10, **{field: value})


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"inducing": np.zeros((0, 8)), "weights": np.zeros(0)}, "M=0"),
        ({"inducing": np.zeros((10, 7))}, r"inducing must have shape \(M, 8\)"),
        ({"weights": np.zeros(9)}, r"weights must have shape \(10,\)"),
        ({"rbf_lengthscale": -np.ones(8)}, "rbf_lengthscale must be > 0"),
        ({"input_scale": np.zeros(8)}, "input_scale must be > 0"),
        ({"period": None}, "needs field period"),
        ({"input_names": list(reversed(INPUT_NAMES))}, "canonical order"),
        ({"domain_low": MEAN + SCALE, "domain_high": MEAN - SCALE}, "domain_low > domain_high"),
        ({"std_threshold": 1.0}, "must be given together"),
        ({"clamp": float("inf")}, "non-finite value in clamp"),
        ({"metadata": {"x": object()}}, "unsupported type"),
    ],
)
def test_bad_spec_rejected(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(NapasError, match=match):
        make_spec("linear_rbf_periodic", m=10, **overrides)


def test_unknown_kernel_rejected() -> None:
    with pytest.raises(NapasError, match="kernel must be one of"):
        make_spec("matern", m=10)


def test_field_for_other_kernel_rejected() -> None:
    with pytest.raises(NapasError, match="does not use it"):
        make_spec("rbf", m=10, period=0.027, periodic_lengthscale=1.0)


# ---------------------------------------------------------------------- parity
def test_parity_eager(case: dict[str, Any]) -> None:
    module = GPMeanPredictor(case["spec"])
    assert not list(module.parameters())
    assert all(b.dtype == torch.float64 for b in module.buffers())
    with torch.no_grad():
        y = module(torch.from_numpy(case["w"]))
        y1 = module(torch.from_numpy(case["w"][:1]))
        y32 = module(torch.from_numpy(case["w"][:100]).float())
    assert_parity(y.numpy(), case["y_ref"])
    assert_parity(y1.numpy(), case["y_ref"][:1])
    assert y32.dtype == torch.float64 and y32.shape == (100,)


def test_parity_torchscript(case: dict[str, Any]) -> None:
    path = case["dir"] / "predictor.pt"
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        save_torchscript(case["spec"], path)
        module, meta = load_torchscript(path)
    assert not [r for r in rec if "deprecated" in str(r.message)], [str(r.message) for r in rec]
    assert meta["kernel"] == case["kernel"] and meta["format_version"] == 1
    with torch.no_grad():
        assert_parity(module(torch.from_numpy(case["w"])).numpy(), case["y_ref"])
        assert_parity(module(torch.from_numpy(case["w"][:1])).numpy(), case["y_ref"][:1])
        y, ood = module.forward_checked(torch.from_numpy(case["w"]))
    assert_parity(y.numpy(), case["y_ref"])
    assert not ood.any()


def test_parity_torch_export(case: dict[str, Any]) -> None:
    path = case["dir"] / "predictor.pt2"
    save_torch_export(case["spec"], path)
    fn, meta = load_torch_export(path)
    assert meta["outputs"] == ["y", "out_of_domain"]
    with torch.no_grad():
        y, ood = fn(torch.from_numpy(case["w"]))
        y1, _ = fn(torch.from_numpy(case["w"][:1]))
    assert_parity(y.numpy(), case["y_ref"])
    assert_parity(y1.numpy(), case["y_ref"][:1])
    assert ood.dtype == torch.bool and not ood.any()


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


def test_parity_at_domain_corners(tmp_path: Path) -> None:
    """Worst case for the expanded-square cancellation: short lengthscales, box corners."""
    rng = np.random.default_rng(6)
    z = rng.choice([-3.0, 3.0], (500, 8)) * rng.uniform(0.9, 1.0, (500, 8))
    inducing = z[:200] + 0.1 * rng.standard_normal((200, 8))  # |u|^2 ~ 1800 near a point
    spec = make_spec(
        "linear_rbf_periodic",
        seed=5,
        rbf_lengthscale=np.full(8, 0.2),
        inducing=inducing,
        linear_variance=[0.0, 0.0],  # let the stationary (cancelling) part dominate
        output_mean=0.0,
    )
    w = MEAN + z * SCALE
    y_ref = reference_predict(spec, w)
    assert np.max(np.abs(y_ref)) > 1.0  # the stationary part is not negligible here
    with torch.no_grad():
        assert_parity(GPMeanPredictor(spec)(torch.from_numpy(w)).numpy(), y_ref)
    if CC is not None:
        _, c_path = write_c_predictor(spec, tmp_path)
        cp = CPredictor(compile_c_predictor(c_path, tmp_path / "corners.so"))
        assert_parity(cp.predict_batch(w), y_ref)


# ---------------------------------------------------------------------- out of domain, clamp
@pytest.fixture(scope="module")
def ood_case(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    spec0 = make_spec("linear_rbf_periodic", m=40, variance=True, seed=7)
    rng = np.random.default_rng(3)
    w = in_domain_inputs(400, seed=4)
    w[:40] = MEAN + rng.uniform(-5, 5, (40, 8)) * SCALE  # some outside the box
    for v in range(8):  # each dimension just outside, low and high
        w[40 + v] = MEAN
        w[40 + v, v] = spec0.domain_high[v] + 1e-3 * SCALE[v]
        w[48 + v] = MEAN
        w[48 + v, v] = spec0.domain_low[v] - 1e-3 * SCALE[v]
    w[56, 3] = np.nan
    w[57, 0] = np.inf
    w[58, 7] = -np.inf
    finite = np.isfinite(w).all(1)
    std = reference_std(spec0, w[finite])
    y_ref = reference_predict(spec0, w[finite])
    # threshold in a wide gap of the std distribution (no ties within rounding)
    srt = np.sort(std)
    gaps = np.diff(srt[len(srt) // 4 : 3 * len(srt) // 4])
    i = int(np.argmax(gaps)) + len(srt) // 4
    threshold = 0.5 * (srt[i] + srt[i + 1])
    clamp = 0.6 * float(np.max(np.abs(y_ref)))
    spec = make_spec(
        "linear_rbf_periodic", m=40, variance=True, seed=7, std_threshold=threshold, clamp=clamp
    )
    expected_ood = reference_out_of_domain(spec, w)
    expected_y = np.zeros(len(w))
    expected_y[finite] = np.clip(y_ref, -clamp, clamp)
    assert expected_ood.sum() > 60 and (~expected_ood).sum() > 100  # both classes present
    assert (np.abs(y_ref) > clamp).any()
    return {
        "spec": spec,
        "w": w,
        "ood": expected_ood,
        "y": expected_y,
        "std": std,
        "finite": finite,
        "dir": tmp_path_factory.mktemp("ood"),
    }


def _check_ood(y: Any, ood: Any, case: dict[str, Any]) -> None:
    y, ood = np.asarray(y), np.asarray(ood)
    np.testing.assert_array_equal(ood.astype(bool), case["ood"])
    assert np.isfinite(y).all() and (np.abs(y) <= case["spec"].clamp).all()
    assert (y[~case["finite"]] == 0.0).all()
    np.testing.assert_allclose(y, case["y"], rtol=0, atol=RTOL * case["spec"].clamp)


def test_ood_and_clamp_eager_and_torchscript(ood_case: dict[str, Any]) -> None:
    module = GPMeanPredictor(ood_case["spec"])
    save_torchscript(ood_case["spec"], ood_case["dir"] / "p.pt")
    scripted, _ = load_torchscript(ood_case["dir"] / "p.pt")
    w = torch.from_numpy(ood_case["w"])
    for m in (module, scripted):
        with torch.no_grad():
            y, ood = m.forward_checked(w)
            _check_ood(y, ood, ood_case)
            np.testing.assert_array_equal(m(w).numpy(), y.numpy())
            std = m.predictive_std(w[torch.from_numpy(ood_case["finite"])]).numpy()
        np.testing.assert_allclose(std, ood_case["std"], rtol=1e-8, atol=1e-14)


def test_ood_and_clamp_torch_export(ood_case: dict[str, Any]) -> None:
    save_torch_export(ood_case["spec"], ood_case["dir"] / "p.pt2")
    fn, _ = load_torch_export(ood_case["dir"] / "p.pt2")
    y, ood = fn(torch.from_numpy(ood_case["w"]))
    _check_ood(y, ood, ood_case)
    save_torch_export(ood_case["spec"], ood_case["dir"] / "plain.pt2", checked=False)
    fn2, meta = load_torch_export(ood_case["dir"] / "plain.pt2")
    assert meta["outputs"] == ["y"]
    np.testing.assert_array_equal(fn2(torch.from_numpy(ood_case["w"])).numpy(), y.numpy())


@needs_cc
def test_ood_and_clamp_c(ood_case: dict[str, Any]) -> None:
    _, c_path = write_c_predictor(ood_case["spec"], ood_case["dir"])
    cp = CPredictor(compile_c_predictor(c_path, ood_case["dir"] / "ood.so"))
    y, ood = cp.predict_checked_batch(ood_case["w"])
    _check_ood(y, ood, ood_case)
    np.testing.assert_array_equal(cp.predict_batch(ood_case["w"]), y)
    flags = [cp.out_of_domain(row) for row in ood_case["w"]]
    np.testing.assert_array_equal(flags, ood_case["ood"])


# ---------------------------------------------------------------------- bad inputs
def test_wrong_input_width(tmp_path: Path) -> None:
    spec = make_spec("rbf", m=10)
    bad = torch.zeros(3, 7, dtype=torch.float64)
    msg = r"predictor expects inputs of shape \(B, 8\), got \[3, 7\]"
    with pytest.raises(RuntimeError, match=msg):
        GPMeanPredictor(spec)(bad)
    save_torchscript(spec, tmp_path / "p.pt")
    scripted, _ = load_torchscript(tmp_path / "p.pt")
    with pytest.raises((RuntimeError, torch.jit.Error), match=msg):  # jit.Error: not a subclass
        scripted(bad)
    save_torch_export(spec, tmp_path / "p.pt2")
    fn, _ = load_torch_export(tmp_path / "p.pt2")
    with pytest.raises(Exception, match=r"w.size\(\)\[1\] == 8"):
        fn(bad)
    loaded = load_predictor(tmp_path / "p.pt2")
    with pytest.raises(NapasError, match=r"expects inputs of shape \(B, 8\), got \(3, 7\)"):
        loaded.predict(bad.numpy())


@needs_cc
def test_wrong_input_width_c(tmp_path: Path) -> None:
    _, c_path = write_c_predictor(make_spec("rbf", m=10), tmp_path)
    cp = CPredictor(compile_c_predictor(c_path, tmp_path / "w.so"))
    with pytest.raises(NapasError, match="expects 8 inputs"):
        cp.predict([0.0] * 7)
    with pytest.raises(NapasError, match=r"shape \(B, 8\)"):
        cp.predict_batch(np.zeros((2, 9)))


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("artifacts")
    spec = make_spec("linear_rbf", m=20)
    return {
        "pt": save_torchscript(spec, d / "predictor.pt"),
        "pt2": save_torch_export(spec, d / "predictor.pt2"),
        "spec": save_spec(spec, d / "spec.pt"),
        "dir": d,
    }


def _damaged(src: Path, dst: Path, how: str) -> Path:
    data = bytearray(src.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "garbage":
        data = bytearray(np.random.default_rng(0).integers(0, 256, len(data), dtype=np.uint8))
    elif how == "flipped":  # corrupt bytes inside the largest stored member
        with zipfile.ZipFile(src) as zf:
            info = max(zf.infolist(), key=lambda i: i.file_size)
        off = info.header_offset  # local header: its extra field (alignment padding) differs
        n_name = int.from_bytes(data[off + 26 : off + 28], "little")
        n_extra = int.from_bytes(data[off + 28 : off + 30], "little")
        start = off + 30 + n_name + n_extra
        for i in range(start + 8, start + 40):
            data[i] ^= 0xFF
    elif how == "empty":
        data = bytearray()
    dst.write_bytes(bytes(data))
    return dst


def _rewrite_meta(src: Path, dst: Path, **changes: Any) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename.endswith("extra/meta.json"):
                meta = json.loads(data)
                meta.update(changes)
                data = json.dumps(meta).encode()
            zout.writestr(info, data)
    return dst


@pytest.mark.parametrize("kind", ["pt", "pt2", "spec"])
@pytest.mark.parametrize("how", ["truncated", "garbage", "flipped", "empty"])
def test_damaged_file_raises(artifacts: dict[str, Path], kind: str, how: str) -> None:
    src = artifacts[kind]
    suffix = ".pt2" if kind == "pt2" else ".pt"
    bad = _damaged(src, artifacts["dir"] / f"bad_{kind}_{how}{suffix}", how)
    loader = {"pt": load_torchscript, "pt2": load_torch_export, "spec": load_spec}[kind]
    for fn in (loader, load_predictor):
        with pytest.raises(NapasError) as err:
            fn(bad)
        assert str(bad) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("kind", ["pt", "pt2"])
def test_incompatible_meta_raises(artifacts: dict[str, Path], kind: str) -> None:
    src = artifacts[kind]
    d = artifacts["dir"]
    v2 = _rewrite_meta(src, d / f"v2.{kind}", format_version=2)
    with pytest.raises(NapasError, match=f"{v2}.*incompatible format_version 2"):
        load_predictor(v2)
    layout = _rewrite_meta(src, d / f"layout.{kind}", input_names=["x_T_M", "y_T_M"])
    with pytest.raises(NapasError, match="input layout"):
        load_predictor(layout)


def test_pickled_payload_in_pt2_refused(artifacts: dict[str, Path]) -> None:
    """A .pt2 whose weights config asks for unpickling is refused before torch sees it."""
    src, dst = artifacts["pt2"], artifacts["dir"] / "pickled.pt2"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename.endswith("model_weights_config.json"):
                cfg = json.loads(data)
                for entry in cfg["config"].values():
                    entry["use_pickle"] = True
                data = json.dumps(cfg).encode()
            zout.writestr(info, data)
    with pytest.raises(NapasError, match="refusing to unpickle"):
        load_torch_export(dst)


def test_missing_file_raises(tmp_path: Path) -> None:
    for fn in (load_torchscript, load_torch_export, load_spec, load_predictor):
        with pytest.raises(NapasError, match="does not exist"):
            fn(tmp_path / "nope.pt")


# ---------------------------------------------------------------------- loaders, metadata
def test_load_predictor_dispatch(artifacts: dict[str, Path]) -> None:
    spec = load_spec(artifacts["spec"])
    w = in_domain_inputs(64)
    y_ref = reference_predict(spec, w)
    for key, kind in (("pt", "torchscript"), ("pt2", "torch_export"), ("spec", "spec")):
        loaded = load_predictor(artifacts[key])
        assert loaded.kind == kind
        assert_parity(loaded.predict(w), y_ref)
        y, ood = loaded.predict_checked(w)
        assert_parity(y, y_ref)
        assert not ood.any()
        assert loaded.meta["dataset_sha256"] == "ab" * 32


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


def test_meta_contents(artifacts: dict[str, Path]) -> None:
    _, meta = load_torchscript(artifacts["pt"])
    for key in (
        "kernel",
        "hyperparameters",
        "input_names",
        "input_units",
        "input_mean",
        "input_scale",
        "domain_low",
        "domain_high",
        "package_version",
        "dataset_sha256",
        "format_version",
        "clamp",
    ):
        assert key in meta, key
    assert meta["input_units"] == ["m", "m", "m", "m", "m", "rad", "rad", "rad"]
    assert meta["hyperparameters"]["linear_variance"] == [0.3, 0.5]
    assert meta["metadata"]["hyperparameters"] == {"noise_variance": 0.01}


# ---------------------------------------------------------------------- torch-only load
_STANDALONE = r"""
import json, sys, warnings
import torch
warnings.filterwarnings("ignore", category=DeprecationWarning)
pt, pt2, wfile = sys.argv[1:4]
w = torch.load(wfile, weights_only=True)
extra = {"meta.json": ""}
m = torch.jit.load(pt, _extra_files=extra)
meta = json.loads(extra["meta.json"])
y_ts = m(w)
y_ck, ood = m.forward_checked(w)
extra2 = {"meta.json": ""}
f = torch.export.load(pt2, extra_files=extra2).module()
y_ex, ood_ex = f(w)
y_one, _ = f(w[:1])
assert "napas_gpt" not in sys.modules, "napas_gpt was imported"
assert "gpytorch" not in sys.modules, "gpytorch was imported"
print(json.dumps({
    "ts": y_ts.tolist(), "ex": y_ex.tolist(), "one": y_one.tolist(),
    "ood": ood.tolist() + ood_ex.tolist(),
    "kernel": meta["kernel"], "kernel2": json.loads(extra2["meta.json"])["kernel"],
}))
"""


def test_load_without_napas_gpt(artifacts: dict[str, Path]) -> None:
    spec = load_spec(artifacts["spec"])
    w = in_domain_inputs(16)
    wfile = artifacts["dir"] / "w.pt"
    torch.save(torch.from_numpy(w), wfile)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            _STANDALONE,
            str(artifacts["pt"]),
            str(artifacts["pt2"]),
            str(wfile),
        ],
        capture_output=True,
        text=True,
        cwd=artifacts["dir"],
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    y_ref = reference_predict(spec, w)
    assert_parity(np.array(out["ts"]), y_ref)
    assert_parity(np.array(out["ex"]), y_ref)
    assert_parity(np.array(out["one"]), y_ref[:1])
    assert out["kernel"] == out["kernel2"] == "linear_rbf"
    assert not any(out["ood"])


def test_spec_file_loads_with_plain_torch(artifacts: dict[str, Path]) -> None:
    raw = torch.load(io.BytesIO(artifacts["spec"].read_bytes()), weights_only=True)
    assert PredictorSpec.from_dict(raw).n_inducing == 20


def test_training_domain_widens_the_box_by_lengthscales():
    rng = np.random.default_rng(0)
    w = MEAN + SCALE * rng.standard_normal((200, 8))
    lengthscale = 2.0 * SCALE
    low, high = training_domain(w, lengthscale, 0.25)
    np.testing.assert_allclose(low, w.min(0) - 0.5 * SCALE, rtol=0, atol=1e-15)
    np.testing.assert_allclose(high, w.max(0) + 0.5 * SCALE, rtol=0, atol=1e-15)
    bare = training_domain(w, None)
    np.testing.assert_array_equal(bare[0], w.min(0))
    with pytest.raises(NapasError, match="domain margin"):
        training_domain(w, lengthscale, -1.0)
    with pytest.raises(NapasError, match="8 finite values"):
        training_domain(w, lengthscale[:3], 0.25)
