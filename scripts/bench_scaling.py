"""How one training step grows with N: exact GP (ours vs stock gpytorch) and sparse GPs.

One step = the training objective's forward and backward to every hyperparameter, float64,
the paper kernel Linear + RBF x Periodic on the 8 inputs (:mod:`napas_gpt.gp.kernels`), on
N points subsampled from a twin full-stroke grid (``conf/grid/full_stroke.yaml``, with as
many repetitions as the largest N needs), physics-initialised hyperparameters (pitch
0.027 m). The series:

* ``exact ours``: :meth:`DisturbanceGP.marginal_log_likelihood` (dense Cholesky, custom
  backward, :mod:`napas_gpt.gp.mll`);
* ``exact stock``: the same model and kernel through gpytorch's
  ``ExactMarginalLogLikelihood`` with default settings (CG / Lanczos above N = 800);
* ``sgpr``: :meth:`SparseGPR.collapsed_bound` (gpytorch ``InducingPointKernel``, Titsias'
  bound; our SGPR *is* this gpytorch step), M = ``--m`` inducing points;
* ``sr ours``: :meth:`SubsetOfRegressors.marginal_log_likelihood` (our SR evidence,
  Cholesky factors of M x M matrices, O(N M^2)), same M.

**Time** is wall-clock (median of up to 3 steps while they take < 3 s together). **Memory**
is the step's peak resident set above the resident set before it: ``/proc/self/clear_refs``
resets the kernel's high-water mark ``VmHWM``, then ``VmHWM - VmRSS(before)`` after the step.
It counts every page the step touched (torch's CPU allocator, LAPACK workspace), not just
tensors; glibc returns blocks above its mmap threshold (<= 32 MiB) to the system on free,
so the large N x N buffers of an earlier point do not hide a later one's.

**On a GPU** (``--device cuda``) the time waits for the device (``torch.cuda.synchronize``)
and the memory is ``torch.cuda.max_memory_allocated`` above the allocation before the step
(tensors only; the caching allocator's reserve and the CUDA context are not counted); the
available memory is the device's free memory.

**Stops.** A series stops at the first N whose step is predicted (from the last two points'
log-log slope) to take longer than ``--cap-s`` or the time left of ``--budget-s``, or to need
more memory than the machine has available; that N is printed as "stops at" with the reason,
and the extrapolated N at 10 min and at the available memory is printed for every series.

    python scripts/bench_scaling.py                        # defaults: < 15 min on 2 cores
    python scripts/bench_scaling.py --exact-n 500,1000 --sparse-n 1000,5000 --m 100 --figure /tmp/s.png

The last line is ``ratio ours/stock: <t_ours / t_stock> at N=<largest N both exact series ran>``.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import platform
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gpytorch
import numpy as np
import torch

from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.sparse import SparseGPR, SubsetOfRegressors
from napas_gpt.twin.config import grid_config, twin_config
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin

PITCH = 0.027  # m, the twin's magnet pitch (MagnetPitchRipple's default)
TEN_MINUTES = 600.0
CPU = torch.device("cpu")


# -- measurement ------------------------------------------------------------------------
def _status_kib(key: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def available_gib(device: torch.device = CPU) -> float:
    """Free device memory, or ``MemAvailable`` of ``/proc/meminfo``, in GiB (inf: unknown)."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0] / 2**30
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return math.inf


def measure(step: Callable[[], None], device: torch.device = CPU) -> tuple[float, float | None]:
    """(median wall seconds, peak GiB above the start) of ``step`` (module docstring)."""
    gc.collect()
    if device.type == "cuda":
        return _measure_cuda(step, device)
    before = _status_kib("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
        resettable = True
    except OSError:
        resettable = False
    times: list[float] = []
    while len(times) < 3 and sum(times) < 3.0:
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    peak = _status_kib("VmHWM")
    mem = max(peak - before, 0) / 2**20 if resettable and peak and before else None
    return statistics.median(times), mem


def _measure_cuda(step: Callable[[], None], device: torch.device) -> tuple[float, float]:
    torch.cuda.synchronize(device)
    torch.cuda.empty_cache()
    before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    times: list[float] = []
    while len(times) < 3 and sum(times) < 3.0:
        t0 = time.perf_counter()
        step()
        torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated(device)
    return statistics.median(times), max(peak - before, 0) / 2**30


# -- the steps --------------------------------------------------------------------------
def twin_points(n_max: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Inputs (physical, N x 8) and targets of a full-stroke twin grid with enough
    repetitions for ``n_max`` points, the repetition order shuffled once (seeded)."""
    full = {**grid_config(), "x_max": 0.21, "y_max": 0.21}
    per_rep = len(GridSpec(**full).points())
    spec = GridSpec(**{**full, "repetitions": max(1, math.ceil(n_max / per_rep))})
    ds = grid_experiment(build_twin(twin_config()), spec, seed=seed)
    order = np.random.default_rng(seed).permutation(len(ds.y))
    return ds.w[order], ds.y[order]


def _exact_model(w: np.ndarray, y: np.ndarray, device: torch.device) -> DisturbanceGP:
    model = DisturbanceGP(w, y)
    model.initialize_from_physics(pitch=PITCH)
    model.train()
    return model.to(device)


def _stepper(params: list[torch.Tensor], loss_fn: Callable[[], torch.Tensor]) -> Callable[[], None]:
    def step() -> None:
        for p in params:
            p.grad = None
        loss_fn().backward()

    return step


def make_step(
    series: str, w: np.ndarray, y: np.ndarray, m: int, device: torch.device
) -> Callable[[], None]:
    """The forward + backward of ``series`` on these N points, on ``device``."""
    model = _exact_model(w, y, device)
    if series == "exact ours":
        return _stepper(list(model.parameters()), lambda: -model.marginal_log_likelihood())
    if series == "exact stock":
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        z, t = model.train_z, model.train_targets
        return _stepper(list(model.parameters()), lambda: -mll(model(z), t))
    idx = torch.randperm(len(y), generator=torch.Generator().manual_seed(0))[:m].to(device)
    if series == "sgpr":
        sgpr = SparseGPR.from_exact(model, model.train_z[idx])
        sgpr.train()
        return _stepper(list(sgpr.parameters()), lambda: -sgpr.collapsed_bound())
    if series == "sr ours":
        sr = SubsetOfRegressors.from_exact(model, model.train_z[idx])
        sr.train()
        return _stepper(list(sr.parameters()), lambda: -sr.marginal_log_likelihood())
    raise ValueError(f"unknown series {series!r}")


# -- a series with its stop rule --------------------------------------------------------
@dataclass
class Series:
    name: str
    sizes: list[int]
    n: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    gib: list[float | None] = field(default_factory=list)
    stop: str | None = None

    def slope(self, values: list[float]) -> float | None:
        """Least-squares log-log slope over the points above 1/10 of the largest N."""
        pts = [(n, v) for n, v in zip(self.n, values) if v and v > 0 and n * 10 >= max(self.n)]
        if len(pts) < 2:
            return None
        x, v = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
        return float(np.polyfit(x, v, 1)[0])

    def predict(self, n: int, values: list[float | None], default_slope: float) -> float | None:
        known = [(k, v) for k, v in zip(self.n, values) if v and v > 0]
        if not known:
            return None
        if len(known) >= 2:
            (n0, v0), (n1, v1) = known[-2], known[-1]
            slope = max(math.log(v1 / v0) / math.log(n1 / n0), 0.0)
        else:
            (n1, v1), slope = known[-1], default_slope
        return v1 * (n / n1) ** slope

    def extrapolate(self, values: list[float | None], limit: float) -> float | None:
        """The N at which ``values`` (fitted power law) reach ``limit``."""
        s = self.slope([v or 0.0 for v in values])
        known = [(k, v) for k, v in zip(self.n, values) if v and v > 0]
        if s is None or s <= 0 or not known:
            return None
        n1, v1 = known[-1]
        return n1 * (limit / v1) ** (1.0 / s)


def run_point(
    series: Series, n: int, data: tuple[np.ndarray, np.ndarray], args, deadline: float
) -> bool:
    """Measure ``series`` at ``n`` unless its stop rule says no; False once it stopped."""
    if series.stop is not None:
        return False
    exact = series.name.startswith("exact")
    t_pred = series.predict(n, series.seconds, 3.0 if exact else 1.0)
    m_pred = series.predict(n, series.gib, 2.0 if exact else 1.0)
    left = deadline - time.perf_counter()
    avail = available_gib(args.device)
    if t_pred is not None and t_pred > min(args.cap_s, left):
        why = "cap" if args.cap_s <= left else "time left"
        series.stop = f"N={n}: predicted {t_pred:.0f} s > {why} {min(args.cap_s, left):.0f} s"
    elif m_pred is not None and m_pred > 0.9 * avail:
        series.stop = f"N={n}: predicted {m_pred:.1f} GiB > 0.9 x {avail:.1f} GiB available"
    if series.stop is not None:
        return False
    try:
        step = make_step(series.name, data[0][:n], data[1][:n], args.m, args.device)
        seconds, gib = measure(step, args.device)
    except (RuntimeError, MemoryError) as err:
        series.stop = f"N={n}: {type(err).__name__}: {str(err).splitlines()[0][:120]}"
        return False
    finally:
        step = None
        gc.collect()
    series.n.append(n)
    series.seconds.append(seconds)
    series.gib.append(gib)
    mem = "n/a" if gib is None else f"{gib:.3f} GiB"
    print(f"  {series.name:12s} N={n:6d}: {seconds:9.3f} s  {mem}", flush=True)
    return True


# -- output -----------------------------------------------------------------------------
def report(all_series: list[Series], device: torch.device) -> None:
    print("\n| series | N | step (s) | peak memory (GiB) |\n|---|---|---|---|")
    for s in all_series:
        for n, t, g in zip(s.n, s.seconds, s.gib):
            print(f"| {s.name} | {n} | {t:.3f} | {'n/a' if g is None else f'{g:.3f}'} |")
    avail = available_gib(device)
    print("\n| series | slope time | slope memory | stops at | N at 10 min | N at memory |")
    print("|---|---|---|---|---|---|")
    for s in all_series:
        st, sm = s.slope(s.seconds), s.slope([g or 0.0 for g in s.gib])
        n10, nmem = s.extrapolate(s.seconds, TEN_MINUTES), s.extrapolate(s.gib, avail)
        print(
            f"| {s.name} | {_num(st, '.2f')} | {_num(sm, '.2f')} | {s.stop or 'ran all'} | "
            f"{_num(n10, '.0f')} | {_num(nmem, '.0f')} ({avail:.0f} GiB) |"
        )


def _num(x: float | None, fmt: str) -> str:
    if x is None:
        return "n/a"
    return "> 1e7" if x > 1e7 else format(x, fmt)


def figure(all_series: list[Series], path: Path, device: torch.device) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(10, 4))
    for s in all_series:
        if not s.n:
            continue
        ax_t.loglog(s.n, s.seconds, "o-", label=s.name)
        mem = [(n, g) for n, g in zip(s.n, s.gib) if g and g > 0]
        if mem:
            ax_m.loglog(*zip(*mem), "o-", label=s.name)
    ax_t.axhline(TEN_MINUTES, color="grey", ls=":", label="10 min")
    ax_m.axhline(available_gib(device), color="grey", ls=":", label="available")
    for ax, label in (
        (ax_t, "one step, forward + backward (s)"),
        (ax_m, f"peak memory of the step on {device.type} (GiB)"),
    ):
        ax.set_xlabel("training points N")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"figure: {path}")


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("error: --device cuda but CUDA is not available")
        return torch.cuda.get_device_name(device)
    return "cpu"


def _ints(text: str) -> list[int]:
    return sorted({int(v) for v in text.split(",") if v.strip()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--exact-n", type=_ints, default=_ints("1000,2000,3600,7000,10000,14000"))
    parser.add_argument(
        "--sparse-n", type=_ints, default=_ints("1000,3600,10000,30000,61206,100000")
    )
    parser.add_argument("--m", type=int, default=500, help="inducing points of sgpr / sr")
    parser.add_argument("--cap-s", type=float, default=150.0, help="most seconds for one step")
    parser.add_argument("--budget-s", type=float, default=780.0, help="all steps together")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", type=torch.device, default=CPU)
    parser.add_argument("--figure", type=Path, default=Path("docs/figures/bench_scaling.png"))
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=gpytorch.utils.warnings.GPInputWarning)
    torch.manual_seed(args.seed)
    device_name = _device_name(args.device)  # refuses an absent device before anything
    print(
        f"bench_scaling: float64 | torch {torch.__version__} gpytorch {gpytorch.__version__} | "
        f"{torch.get_num_threads()} threads | {platform.machine()} | "
        f"load avg {os.getloadavg()[0]:.2f} | {available_gib(args.device):.1f} GiB available | "
        f"M={args.m} | {device_name}"
    )
    start = time.perf_counter()
    # The exact series may use 65 % of the budget; the sparse ones keep the rest.
    exact_deadline, deadline = start + 0.65 * args.budget_s, start + args.budget_s
    data = twin_points(max(args.exact_n + args.sparse_n), args.seed)
    for name in ("exact ours", "exact stock", "sgpr", "sr ours"):  # warm-up (lazy init)
        step = make_step(name, data[0][:300], data[1][:300], min(args.m, 100), args.device)
        measure(step, args.device)
    exact = [Series("exact ours", args.exact_n), Series("exact stock", args.exact_n)]
    sparse = [Series("sgpr", args.sparse_n), Series("sr ours", args.sparse_n)]
    for n in args.exact_n:
        ran = [run_point(s, n, data, args, exact_deadline) for s in exact]
        if not any(ran):
            break
    for n in args.sparse_n:
        if not any([run_point(s, n, data, args, deadline) for s in sparse]):
            break
    all_series = exact + sparse
    report(all_series, args.device)
    figure(all_series, args.figure, args.device)
    print(f"load avg at end: {os.getloadavg()[0]:.2f}")
    both = sorted(set(exact[0].n) & set(exact[1].n))
    if not both:
        print("ratio ours/stock: nan (no N where both exact series ran)")
        return
    n = both[-1]
    t_ours = exact[0].seconds[exact[0].n.index(n)]
    t_stock = exact[1].seconds[exact[1].n.index(n)]
    print(f"ratio ours/stock: {t_ours / t_stock:.4f} at N={n}")


if __name__ == "__main__":
    main()
