"""Time the exported GP predictors against gpytorch's own cached-mean prediction.

Model: an M=200 Subset-of-Regressors predictor (kernel ``linear_rbf_periodic``) built from
a quick exact GP fit on twin data (``conf/twin/napas.yaml``, 4 mm grid, 3 repetitions,
N=1000 training points, a few dozen Adam steps; inducing points a seeded random subset of
the training points), or the spec given with ``--spec``.

Modes, each computing the clamped posterior mean in float64:

* ``gpytorch``: the same posterior mean as gpytorch computes it, in eval mode under
  ``no_grad`` and ``fast_pred_var`` with the prediction cache warmed (first call not
  timed): an ``ExactGP`` (our kernel, :func:`~napas_gpt.gp.kernels.build_kernel`) on the
  M inducing points with targets ``(K + s^2 I) weights``, so its cached ``alpha`` is the
  SR weight vector and each call needs one 1 x M kernel row. With the twin fit,
  ``gpytorch_sgpr`` also times :class:`~napas_gpt.gp.sparse.SparseGPR`
  (``InducingPointKernel`` on the same points and hyperparameters, diagonal correction
  off: the same mean), which gpytorch evaluates at O(N M) per call. Standardisation and
  the clamp are part of the timed gpytorch calls (and ``skip_posterior_variances``: mean
  only). The ratios ``/gpytorch`` divide by the faster gpytorch variant of each column.
* ``eager``: :class:`~napas_gpt.export.GPMeanPredictor` (``module.forward``);
* ``torchscript``: ``predictor.pt`` loaded with ``load_torchscript`` (``module.forward``),
  under ``torch.no_grad()``; single calls also under ``torch.inference_mode()``;
* ``torch_export``: ``predictor.pt2`` (saved with ``checked=False``: y only) loaded with
  ``load_torch_export``;
* ``c_ctypes``: the compiled C library called through ctypes with a prebuilt pointer
  (portable ``-O3`` and ``-O3 -march=native -ffp-contract=fast`` builds); batch also on
  two Python threads (ctypes releases the GIL), one half each;
* ``c_driver``: a small C program (``scripts/bench_predict/driver.c``, linked with ``napas_ff.c``)
  timing the call loop in C: single = median over chunks of 16 back-to-back calls,
  batch = ``napas_ff_predict_batch`` over 10k rows;
* ``native+openmp``: the native build with ``-fopenmp`` (batch only: the generated batch
  functions share the rows over the OpenMP threads; single calls are the native code);
* ``torchscript (libtorch C++)``: the same ``predictor.pt`` loaded and called from a small
  C++ program linked against this torch's libtorch (how a real-time C++ controller runs
  TorchScript: no Python call overhead, ``c10::InferenceMode``), single calls timed alone
  on 1 intra-op thread; batch with 1 and all threads. Needs a C++ compiler and torch's
  headers (the wheel ships them); ``--no-libtorch`` skips it (the build takes ~20 s).

Single sample: ``torch.set_num_threads(1)`` (as a real-time thread would), every call
timed on its own, modes interleaved in rounds, medians reported (a call of a few us is
rarely preempted, so these hold up on a loaded machine). Batch: 10k rows, torch modes
with 1 thread and with all threads (the faster is reported, column ``thr``), median over
repeats of the wall time and of the process CPU time (all threads):
a batch call of many ms is preempted on a loaded machine, so the wall number measures the
machine's share as much as the code; ``us/sample cpu`` is the compute cost per sample
(CPU-seconds, summed over threads), ``M/cpu-s`` its inverse. Compare the ratios (same
process, same moment) rather than absolute numbers across runs.

With a C compiler it also measures one core's FP64 multiply-add peak (12 independent
8-lane chains) and prints the batch bound it implies: predictions/s if every FP issue slot
of every core did useful work (``M (F + 1)`` multiply-adds plus ~18/8 slots per ``exp`` and
prediction, see :func:`batch_bound`), and how close the fastest mode comes to it.

The last line is ``ratio torchscript_single/gpytorch_single: <x>``.

    python scripts/bench_predict.py                      # twin fit, M=200
    python scripts/bench_predict.py --spec outputs/train/.../predictor_spec.pt
    python scripts/bench_predict.py --single-repeats 500 --batch-repeats 3   # quicker
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import os
import platform
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gpytorch
import numpy as np
import torch

from napas_gpt.errors import NapasError, exit_on_user_error
from napas_gpt.export.c_export import compile_c_predictor, find_c_compiler, write_c_predictor
from napas_gpt.export.oracle import reference_predict
from napas_gpt.export.pipeline import parity_inputs
from napas_gpt.export.spec import PredictorSpec, load_spec
from napas_gpt.export.torch_export import (
    GPMeanPredictor,
    load_torch_export,
    load_torchscript,
    save_torch_export,
    save_torchscript,
)
from napas_gpt.twin.config import twin_config

ROOT = Path(__file__).resolve().parents[1]
DT = torch.float64
NATIVE_FLAGS = ["-march=native", "-ffp-contract=fast"]
OPENMP = "native+openmp"
LIBTORCH = "torchscript (libtorch C++)"
TS_INFERENCE = "torchscript (inference_mode)"
TARGETS = {"torchscript_single_us": 10.0, "c_single_us": 1.0, "batch_pred_per_s": 10e6}
DRIVERS = Path(__file__).resolve().with_suffix("")
"""``scripts/bench_predict/``: the timing programs (``driver.c``, ``fp64_peak.c``,
``driver_libtorch.cpp``), compiled into a temp dir at run time."""


EXP_VECTOR_OPS = 18
"""FP vector instructions per 8 ``exp`` in the generated C (range reduction, degree-13
polynomial, scaling, cutoff blends; read off the ``-O3 -march=native`` assembly)."""


# ---------------------------------------------------------------------- models
def twin_model(n_train: int, m: int, iters: int, seed: int) -> tuple[PredictorSpec, Any, str]:
    """(spec, gpytorch SGPR model, description) from a quick exact fit on twin data."""

    from napas_gpt.data.dataset import paper_split
    from napas_gpt.data.spatial import estimate_pitch
    from napas_gpt.export.from_gp import spec_from_posterior
    from napas_gpt.gp.models import DisturbanceGP
    from napas_gpt.gp.sparse import SparseGPR, SubsetOfRegressors
    from napas_gpt.gp.train import TrainConfig, train_exact
    from napas_gpt.twin.grid import GridSpec, grid_experiment
    from napas_gpt.twin.plant import build_twin

    twin = build_twin(twin_config())
    ds = grid_experiment(twin, GridSpec(step=0.004, repetitions=3), seed=seed)
    split = paper_split(ds, n_train=n_train, seed=seed)
    train_ds = ds.subset(np.isin(ds.experiment, split.train_experiments))
    w, y = ds.w[split.train], ds.y[split.train]
    exact = DisturbanceGP(w, y, "linear_rbf_periodic")
    exact.initialize_from_physics(pitch=estimate_pitch(train_ds))
    t0 = time.perf_counter()
    cfg = TrainConfig(max_iter=iters, min_iter=iters, warm_start_points=0, progress=False)
    train_exact(exact, cfg)
    fit_s = time.perf_counter() - t0
    exact.eval()
    n = exact.train_z.shape[0]
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(n, generator=g)[:m].sort().values
    z = exact.train_z[idx]
    sr = SubsetOfRegressors.from_exact(exact, z)
    spec = spec_from_posterior(
        sr.posterior_mean(),
        domain_low=w.min(0),
        domain_high=w.max(0),
        clamp=5.0 * float(np.abs(y).max()),
        metadata={"dataset_sha256": ds.sha256(), "source": "bench_predict twin fit"},
    )
    sgpr = SparseGPR.from_exact(exact, z)
    sgpr.eval()
    desc = (
        f"SR M={m} linear_rbf_periodic from an exact fit on twin data (4 mm grid x 3 reps,"
        f" N={n}, {iters} Adam steps, {fit_s:.0f} s); gpytorch_sgpr: SGPR"
        f" (InducingPointKernel, N={n}, same Z and hyperparameters)"
    )
    return spec, sgpr, desc


class _ExactOnInducing(gpytorch.models.ExactGP):
    """ExactGP on the spec's M points; targets (K + s^2 I) w give the spec's mean."""

    def __init__(self, z: torch.Tensor, y: torch.Tensor, kernel: Any, lik: Any) -> None:
        super().__init__(z, y, lik)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def exact_on_inducing(spec: PredictorSpec, noise: float | None = None) -> Any:
    """gpytorch ExactGP with the spec's kernel whose posterior mean equals the spec's."""
    from napas_gpt.gp.kernels import build_kernel, kernel_parts

    kernel = build_kernel(spec.kernel)
    rbf, lin = kernel_parts(kernel)
    rbf.lengthscale = torch.tensor(spec.rbf_lengthscale, dtype=DT).reshape(1, 8)
    rbf.outputscale = spec.outputscale
    rbf.set_input_scale(torch.tensor(spec.input_scale, dtype=DT))
    if spec.has_periodic:
        rbf.period_length = spec.period
        rbf.periodic_lengthscale = spec.periodic_lengthscale
    if lin is not None:
        assert spec.linear_variance is not None and spec.linear_offset is not None
        lin.variance = torch.tensor(spec.linear_variance, dtype=DT).reshape(1, -1)
        with torch.no_grad():
            lin.offset.copy_(torch.tensor(spec.linear_offset, dtype=DT).reshape(lin.offset.shape))
    hp = spec.metadata.get("hyperparameters", {})
    s2 = float(noise if noise is not None else hp.get("noise_variance_N2", 1e-2 * spec.outputscale))
    lik = gpytorch.likelihoods.GaussianLikelihood().to(DT)
    lik.noise = s2
    z = torch.tensor(spec.inducing, dtype=DT)
    with torch.no_grad():
        k = kernel(z, z).to_dense()
        y = (k + s2 * torch.eye(len(z), dtype=DT)) @ torch.tensor(spec.weights, dtype=DT)
    model = _ExactOnInducing(z, y, kernel, lik).to(DT)
    model.eval()
    return model


def gpytorch_fn(model: Any, spec: PredictorSpec) -> Callable[[torch.Tensor], torch.Tensor]:
    """``w -> clamped mean`` through gpytorch (standardise, model(z).mean, + output mean)."""
    mean = torch.tensor(spec.input_mean, dtype=DT)
    scale = torch.tensor(spec.input_scale, dtype=DT)
    out_mean, clamp = spec.output_mean, spec.clamp

    def fn(w: torch.Tensor) -> torch.Tensor:
        with (
            gpytorch.settings.fast_pred_var(),
            gpytorch.settings.skip_posterior_variances(True),
            gpytorch.settings.sgpr_diagonal_correction(False),
        ):
            return (model((w - mean) / scale).mean + out_mean).clamp(-clamp, clamp)

    return fn


# ---------------------------------------------------------------------- C
_DP = ctypes.POINTER(ctypes.c_double)


def c_library(c_path: Path, out: Path, flags: list[str]) -> Any:
    lib = ctypes.CDLL(str(compile_c_predictor(c_path, out, extra_flags=flags).resolve()))
    lib.napas_ff_predict.argtypes = [_DP]
    lib.napas_ff_predict.restype = ctypes.c_double
    lib.napas_ff_predict_batch.argtypes = [_DP, ctypes.c_long, _DP]
    lib.napas_ff_predict_batch.restype = None
    return lib


def c_batch_fn(lib: Any, threads: int = 1) -> Callable[[np.ndarray], np.ndarray]:
    def run(w: np.ndarray) -> np.ndarray:
        out = np.empty(len(w))
        if threads == 1:
            lib.napas_ff_predict_batch(w.ctypes.data_as(_DP), len(w), out.ctypes.data_as(_DP))
            return out
        bounds = np.linspace(0, len(w), threads + 1).astype(int)
        jobs = [
            threading.Thread(
                target=lib.napas_ff_predict_batch,
                args=(w[a:b].ctypes.data_as(_DP), b - a, out[a:b].ctypes.data_as(_DP)),
            )
            for a, b in zip(bounds[:-1], bounds[1:])
        ]
        for j in jobs:
            j.start()
        for j in jobs:
            j.join()
        return out

    return run


def _omp_threads() -> int:
    """OpenMP's outer thread count: the first entry of ``$OMP_NUM_THREADS``, else the cores."""
    text = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if not text:
        return os.cpu_count() or 1
    if not text.isdigit() or int(text) < 1:
        raise NapasError(f"OMP_NUM_THREADS={text!r}: expected a positive integer")
    return int(text)


def _key_values(stdout: str) -> dict[str, float]:
    """``"key value key value ..."`` (a timing driver's output) -> dict."""
    vals = stdout.split()
    return {vals[i]: float(vals[i + 1]) for i in range(0, len(vals) - 1, 2)}


def c_driver(
    cc: str, d: Path, c_path: Path, flags: list[str], w: np.ndarray, chunks: int, reps: int
) -> dict[str, float]:
    """Compile the timing driver with ``napas_ff.c`` and run it; ns per call / per sample."""
    src = DRIVERS / "driver.c"
    inputs = d / "inputs.bin"
    np.ascontiguousarray(w, dtype=np.float64).tofile(inputs)
    exe = d / ("driver_" + ("_".join(f.strip("-").replace("=", "") for f in flags) or "portable"))
    cmd = [cc, "-O3", "-std=c99", *flags, "-I", str(c_path.parent), "-o", str(exe)]
    cmd += [str(src), str(c_path), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise NapasError(f"compiling the C timing driver failed: {proc.stderr.strip()[:300]}")
    run = subprocess.run(
        [str(exe), str(inputs), str(len(w)), str(chunks), str(reps)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if run.returncode != 0:
        raise NapasError(f"C timing driver failed (exit {run.returncode}): {run.stderr[:300]}")
    return _key_values(run.stdout)


def fp64_peak(cc: str, d: Path) -> float | None:
    """One core's FP64 multiply-add peak (GFLOP/s, best of 5 runs), or None if no build.

    Best, not median: a virtual CPU whose hyperthread sibling is busy gets about half of
    the core's FP ports, and the bound is about the hardware."""
    src, exe = DRIVERS / "fp64_peak.c", d / "peak"
    cmd = [cc, "-O3", "-std=c99", *NATIVE_FLAGS, "-o", str(exe), str(src)]
    if subprocess.run(cmd, capture_output=True, text=True).returncode != 0:
        return None
    best = 0.0
    for _ in range(5):
        run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
        if run.returncode != 0:
            return None
        best = max(best, float(run.stdout.split()[1]))
    return best


def batch_bound(spec: PredictorSpec, peak_gflops: float, cores: int) -> float:
    """Predictions/s if every FP issue slot of ``cores`` cores did useful work.

    One FMA is 2 flops in ``peak_gflops`` but one issue slot, like every other FP vector
    instruction: a prediction takes ``M (F + 1)`` multiply-adds (exponents and the
    weighted sum) plus ``EXP_VECTOR_OPS / 8`` slots per ``exp`` and lane."""
    f = 24 if spec.has_periodic else 8
    slots = spec.n_inducing * (f + 1 + EXP_VECTOR_OPS)  # per prediction, in lane-slots
    return cores * peak_gflops * 1e9 / 2.0 / slots


def libtorch_driver(
    d: Path, module_path: Path, w: np.ndarray, calls: int, reps: int, threads: int
) -> dict[str, float] | None:
    """Time ``module_path`` from C++ through libtorch (see the module doc); None if no build."""
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    root = Path(torch.__file__).resolve().parent
    inc, lib = root / "include", root / "lib"
    if cxx is None or not (inc / "torch" / "script.h").is_file():
        print("libtorch driver skipped: no C++ compiler or no torch headers")
        return None
    src = DRIVERS / "driver_libtorch.cpp"
    exe, inputs = d / "libtorch_driver", d / "inputs_lt.bin"
    np.ascontiguousarray(w, dtype=np.float64).tofile(inputs)
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    cmd = [cxx, "-O2", "-std=c++17", f"-D_GLIBCXX_USE_CXX11_ABI={abi}", str(src), "-o", str(exe)]
    cmd += ["-I", str(inc), "-I", str(inc / "torch" / "csrc" / "api" / "include")]
    cmd += ["-L", str(lib), f"-Wl,-rpath,{lib}", "-ltorch", "-ltorch_cpu", "-lc10"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"libtorch driver skipped: build failed: {proc.stderr.strip()[:300]}")
        return None
    run = subprocess.run(
        [str(exe), str(module_path), str(inputs), str(len(w)), str(calls), str(reps), str(threads)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if run.returncode != 0:
        raise NapasError(
            f"libtorch timing driver failed (exit {run.returncode}): {run.stderr[:300]}"
        )
    return _key_values(run.stdout)


# ---------------------------------------------------------------------- timing
def time_single(
    fns: dict[str, Callable[[], Any]], repeats: int, rounds: int = 10
) -> dict[str, float]:
    """Median per-call latency (us); every call timed alone, modes interleaved in rounds."""
    samples: dict[str, list[int]] = {k: [] for k in fns}
    per_round = max(1, repeats // rounds)
    clock = time.perf_counter_ns
    for fn in fns.values():
        for _ in range(20):
            fn()
    for _ in range(rounds):
        for key, fn in fns.items():
            out = samples[key]
            for _ in range(per_round):
                t0 = clock()
                fn()
                out.append(clock() - t0)
    return {k: statistics.median(v) / 1e3 for k, v in samples.items()}


def time_batch(
    fns: dict[str, Callable[[], Any]], repeats: int, slow: tuple[str, ...] = ()
) -> dict[str, dict[str, float]]:
    """Median / min wall time and median process CPU time (ms) of one batch call.

    Modes in ``slow`` (seconds per call) are repeated at most 3 times."""
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for fn in fns.values():
        fn()
    for r in range(repeats):
        for key, fn in fns.items():
            if key in slow and r >= 3:
                continue
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            wall[key].append((time.perf_counter() - t0) * 1e3)
            cpu[key].append((time.process_time() - c0) * 1e3)
    return {
        k: {
            "median": statistics.median(wall[k]),
            "min": min(wall[k]),
            "cpu": statistics.median(cpu[k]),
        }
        for k in fns
    }


def _rel(y: Any, y_ref: np.ndarray) -> float:
    y = np.asarray(y.detach().numpy() if hasattr(y, "detach") else y, dtype=np.float64)
    return float(np.max(np.abs(y - y_ref)) / np.max(np.abs(y_ref)))


# ---------------------------------------------------------------------- main
@exit_on_user_error
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", type=Path, help="predictor_spec.pt to time (default: twin fit)")
    parser.add_argument("--m", type=int, default=200, help="inducing points of the twin SR model")
    parser.add_argument("--n-train", type=int, default=1000, help="exact-fit training points")
    parser.add_argument("--iters", type=int, default=30, help="Adam steps of the exact fit")
    parser.add_argument("--single-repeats", type=int, default=3000, help="timed single calls")
    parser.add_argument("--batch", type=int, default=10_000, help="batch size")
    parser.add_argument("--batch-repeats", type=int, default=9, help="timed batch calls")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--no-libtorch", action="store_true", help="skip the C++ (libtorch) TorchScript driver"
    )
    args = parser.parse_args()

    omp_threads = _omp_threads()  # before any work: a bad value fails at once
    batch_threads = torch.get_num_threads()
    load0 = os.getloadavg()
    cc = find_c_compiler()
    cc_version = "none"
    if cc:
        cc_version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
        cc_version = cc_version.splitlines()[0] if cc_version else cc
    print(
        f"bench_predict | torch {torch.__version__} gpytorch {gpytorch.__version__} | {cc_version}"
        f" | {os.cpu_count()} cores, torch threads: 1 (single), 1 and {batch_threads} (batch)"
        f" | {platform.machine()} | load avg {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}"
    )
    sgpr = None
    if args.spec is not None:
        spec = load_spec(args.spec)
        desc = f"spec {args.spec}: {spec.kernel} M={spec.n_inducing}"
    else:
        spec, sgpr, desc = twin_model(args.n_train, args.m, args.iters, args.seed)
    print(f"model: {desc}; gpytorch: ExactGP on the M points (targets (K + s^2 I) w)")
    gp_fns = {"gpytorch": gpytorch_fn(exact_on_inducing(spec), spec)}
    if sgpr is not None:
        gp_fns["gpytorch_sgpr"] = gpytorch_fn(sgpr, spec)

    tmp = Path(tempfile.mkdtemp(prefix="bench_predict_"))
    save_torchscript(spec, tmp / "predictor.pt")
    save_torch_export(spec, tmp / "predictor.pt2", checked=False)
    ts_mod, _ = load_torchscript(tmp / "predictor.pt")
    ex_fn, _ = load_torch_export(tmp / "predictor.pt2")
    eager = GPMeanPredictor(spec).eval()
    libs: dict[str, Any] = {}
    c_path = None
    if cc:
        _, c_path = write_c_predictor(spec, tmp)
        libs["portable -O3"] = c_library(c_path, tmp / "libportable.so", [])
        libs["native"] = c_library(c_path, tmp / "libnative.so", NATIVE_FLAGS)
        try:
            libs[OPENMP] = c_library(c_path, tmp / "libopenmp.so", NATIVE_FLAGS + ["-fopenmp"])
        except NapasError as err:
            print(f"OpenMP build skipped: {err}")

    peak = fp64_peak(cc, tmp) if cc else None
    if peak is not None:
        print(f"FP64 multiply-add peak of one core (C microbenchmark): {peak:.1f} GFLOP/s")
    w_all = parity_inputs(spec, args.batch, seed=args.seed + 1)
    w_t = torch.from_numpy(w_all)
    w1 = w_t[:1].clone()
    w1_np = np.ascontiguousarray(w_all[:1])
    w1_p = w1_np.ctypes.data_as(_DP)

    # parity of every mode against the oracle, on 1000 of the inputs
    y_ref = reference_predict(spec, w_all[:1000], apply_clamp=True)
    with torch.no_grad():
        parity = {}
        for name, fn in gp_fns.items():
            fn(w_t[:2])  # builds gpytorch's prediction cache (not timed)
            parity[name] = _rel(fn(w_t[:1000]), y_ref)
        parity |= {
            "eager": _rel(eager(w_t[:1000]), y_ref),
            "torchscript": _rel(ts_mod(w_t[:1000]), y_ref),
            "torch_export": _rel(ex_fn(w_t[:1000]), y_ref),
        }
    for name, lib in libs.items():
        parity[f"c ({name})"] = _rel(c_batch_fn(lib)(np.ascontiguousarray(w_all[:1000])), y_ref)
    print(
        "parity vs reference_predict (normwise rel. error, 1000 inputs): "
        + ", ".join(f"{k} {v:.1e}" for k, v in parity.items())
    )

    # ------------------------------------------------------------ single sample, 1 thread
    torch.set_num_threads(1)
    ts_fwd, eager_fwd = ts_mod.forward, eager.forward

    def torch_calls(x: torch.Tensor) -> dict[str, Callable[[], Any]]:
        """Every torch-side predictor called on ``x`` (the gpytorch models first)."""
        fns = {**gp_fns, "eager": eager_fwd, "torchscript": ts_fwd, "torch_export": ex_fn}
        return {name: (lambda f=fn: f(x)) for name, fn in fns.items()}

    single_fns = torch_calls(w1)
    for name, lib in libs.items():
        if name != OPENMP:  # the same single-call code as "native"
            single_fns[f"c_ctypes ({name})"] = lambda f=lib.napas_ff_predict: f(w1_p)
    with torch.no_grad():
        single = time_single(single_fns, args.single_repeats)
    with torch.inference_mode():  # what a Python real-time loop should use (no autograd)
        im = time_single({"torchscript": lambda: ts_fwd(w1)}, args.single_repeats)
    single[TS_INFERENCE] = im["torchscript"]

    # ------------------------------------------------------------ batch
    # torch modes at each thread count (on a loaded machine 1 thread often wins: OpenMP
    # barriers spin when the cores are oversubscribed); the best count is reported.
    w_c = np.ascontiguousarray(w_all)
    torch_fns = torch_calls(w_t)
    batch: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        for threads in sorted({1, batch_threads}):
            torch.set_num_threads(threads)
            res = time_batch(torch_fns, args.batch_repeats, slow=tuple(gp_fns))
            for key, val in res.items():
                if key not in batch or val["median"] < batch[key]["median"]:
                    batch[key] = {**val, "threads": threads}
    torch.set_num_threads(batch_threads)
    c_fns: dict[str, Callable[[], Any]] = {}
    for name, lib in libs.items():
        c_fns[f"c_ctypes ({name})"] = functools.partial(c_batch_fn(lib), w_c)
        if name != OPENMP:
            c_fns[f"c_ctypes 2 threads ({name})"] = functools.partial(c_batch_fn(lib, 2), w_c)
    for key, val in time_batch(c_fns, args.batch_repeats).items():
        threads = 2 if "2 threads" in key else omp_threads if OPENMP in key else 1
        batch[key] = {**val, "threads": threads}

    # ------------------------------------------------------------ C driver
    if cc and c_path is not None:
        builds = [("portable -O3", []), ("native", NATIVE_FLAGS)]
        if OPENMP in libs:
            builds.append((OPENMP, NATIVE_FLAGS + ["-fopenmp"]))
        for name, flags in builds:
            res = c_driver(cc, tmp, c_path, flags, w_all, chunks=20_000, reps=args.batch_repeats)
            key = f"c_driver ({name})"
            if name != OPENMP:
                single[key] = res["single_ns"] / 1e3
            per = res["batch_ns"] * args.batch / 1e6  # ms per batch call
            batch[key] = {
                "median": per,
                "min": res["batch_min_ns"] * args.batch / 1e6,
                "cpu": res["batch_cpu_ns"] * args.batch / 1e6,
                "threads": omp_threads if name == OPENMP else 1,
            }
    if not args.no_libtorch:
        lt = libtorch_driver(
            tmp,
            tmp / "predictor.pt",
            w_all,
            args.single_repeats * 5,
            args.batch_repeats,
            batch_threads,
        )
        if lt is not None:
            key = LIBTORCH
            single[key] = lt["single_ns"] / 1e3
            t_best = min({1, batch_threads}, key=lambda t: lt[f"batch{t}_ns"])
            batch[key] = {
                "median": lt[f"batch{t_best}_ns"] / 1e6,
                "min": lt[f"batch{t_best}_min_ns"] / 1e6,
                "cpu": lt[f"batch{t_best}_cpu_ns"] / 1e6,
                "threads": t_best,
            }
    if peak is not None and cc:  # again after the timings: the best of both
        peak = max(peak, fp64_peak(cc, tmp) or 0.0)
    load1 = os.getloadavg()

    # ------------------------------------------------------------ report
    # denominators: the faster gpytorch variant, per column (the conservative choice)
    g1 = min(single[k] for k in gp_fns)
    gb = min(batch[k]["median"] for k in gp_fns)
    n_b = args.batch
    print(
        f"\nsingle: B=1, 1 torch thread, median of {args.single_repeats} calls"
        f" (C driver: of 20000 chunks of 16 calls); batch: B={n_b}, median (min) of"
        f" {args.batch_repeats} calls (gpytorch: 3), wall and process CPU time; thr: threads"
        f" (torch: the faster of 1 and {batch_threads})"
    )
    print("ratios (/gpytorch): against the faster gpytorch variant of each column")
    header = (
        f"{'mode':32s} {'single us':>9s} {'/gpytorch':>9s} | {'batch ms':>8s} {'(min)':>7s}"
        f" {'thr':>3s} {'us/sample':>9s} {'cpu':>6s} {'M/s':>6s} {'M/cpu-s':>7s} {'/gpytorch':>9s}"
    )
    print(header)
    print("-" * len(header))
    for key in dict.fromkeys([*single, *batch]):
        s1, b = single.get(key), batch.get(key)
        s_txt = f"{s1:9.2f} {s1 / g1:9.4f}" if s1 is not None else f"{'-':>9s} {'-':>9s}"
        if b is not None:
            med, cpu = b["median"], b["cpu"]
            b_txt = (
                f"{med:8.2f} {b['min']:7.2f} {b['threads']:3.0f} {med * 1e3 / n_b:9.3f}"
                f" {cpu * 1e3 / n_b:6.3f}"
                f" {n_b / med / 1e3:6.3f} {n_b / max(cpu, 1e-9) / 1e3:7.3f} {med / gb:9.4f}"
            )
        else:
            b_txt = "-"
        print(f"{key:32s} {s_txt} | {b_txt}")
    fastest = min(batch, key=lambda k: batch[k]["median"])
    rate = n_b / batch[fastest]["median"] * 1e3
    cpu_rate = n_b / max(batch[fastest]["cpu"], 1e-9) * 1e3
    ncores = os.cpu_count() or 1
    print(
        f"\nfastest batch mode: {fastest}: {rate / 1e6:.2f} M predictions/s wall"
        f" (best repeat {n_b / batch[fastest]['min'] * 1e3 / 1e6:.2f} M/s);"
        f" {cpu_rate / 1e6:.2f} M predictions per CPU-second"
        f" (<= {ncores * cpu_rate / 1e6:.1f} M/s on {ncores} idle cores)"
    )
    c_keys = [k for k in single if k.startswith("c_")]
    c_best = min(c_keys, key=lambda k: single[k]) if c_keys else None
    ts1 = single["torchscript"]
    print("targets on this machine:")
    ts_best = min(ts1, single[TS_INFERENCE])
    print(
        f"  torchscript single <= 10 us : {ts_best:.2f} us from Python"
        f" -> {'met' if ts_best <= 10 else 'NOT met'}"
    )
    if LIBTORCH in single:
        lt1 = single[LIBTORCH]
        print(
            f"  (torchscript from C++)      : {lt1:.2f} us via libtorch"
            f" -> {'met' if lt1 <= 10 else 'NOT met'}"
        )
    if c_best is not None:
        c1 = single[c_best]
        print(
            f"  C single <= 1 us            : {c1:.3f} us ({c_best})"
            f" -> {'met' if c1 <= 1.0 else 'NOT met'}"
        )
    print(
        f"  >= 10 M predictions/s batch : {rate / 1e6:.2f} M/s ({fastest})"
        f" -> {'met' if rate >= 10e6 else 'NOT met'}"
    )
    if peak is not None:
        bound = batch_bound(spec, peak, ncores)
        print(
            f"  (batch bound at FP64 peak)  : {bound / 1e6:.1f} M/s on {ncores} cores if every"
            f" FP issue slot did useful work; fastest mode at {rate / bound:.0%} of it"
        )
    print(
        f"load avg before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f},"
        f" after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} (wall-clock timings)"
    )
    shutil.rmtree(tmp, ignore_errors=True)  # artifacts, driver, libraries (still mapped: fine)
    print(f"ratio torchscript_single/gpytorch_single: {ts1 / g1:.6f}")


if __name__ == "__main__":
    main()
