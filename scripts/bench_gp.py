"""Time one GP marginal-likelihood step (forward + backward): ours vs stock gpytorch.

Both sides see the same N x 8 float64 inputs (x, y uniform in [0.01, 0.1] m, six pose
inputs ~1e-5 noise, standardised like the model does) and the same random targets, with
default hyperparameters:

* ours:  ``build_kernel("linear_rbf_periodic")`` -> dense K -> ``exact_mll(K, y, noise)``
  (noise added on the diagonal inside; dense Cholesky, custom backward);
* stock: ``ScaleKernel(RBFKernel(ard_num_dims=8) * PeriodicKernel()) + LinearKernel()`` in a
  plain ``ExactGP`` with ``ExactMarginalLogLikelihood``, default gpytorch settings (CG /
  Lanczos above N = 800), and as a secondary line with ``max_cholesky_size(10**5)``.

The last output line is ``ratio ours/stock: <value>`` (median ours / median stock-default).

    python scripts/bench_gp.py              # full size, N = 3600
    python scripts/bench_gp.py --n 300 --repeats 2 --stock-repeats 1
    python scripts/bench_gp.py --full-training   # also one whole training to convergence
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable

import gpytorch
import torch

from napas_gpt.gp.kernels import RBFPeriodicKernel, build_kernel
from napas_gpt.gp.mll import exact_mll

DT = torch.float64


def make_inputs(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Standardised inputs ``z`` (N x 8), their scale (8,), and targets (N,)."""
    gen = torch.Generator().manual_seed(seed)
    xy = 0.01 + 0.09 * torch.rand(n, 2, generator=gen, dtype=DT)
    pose = 1e-5 * torch.randn(n, 6, generator=gen, dtype=DT)
    w = torch.cat([xy, pose], dim=1)
    mean, scale = w.mean(0), w.std(0)
    z = (w - mean) / scale
    y = torch.randn(n, generator=gen, dtype=DT)
    return z, scale, y


def ours_step_factory(z: torch.Tensor, scale: torch.Tensor, y: torch.Tensor) -> Callable[[], float]:
    kernel = build_kernel("linear_rbf_periodic")
    next(k for k in kernel.kernels if isinstance(k, RBFPeriodicKernel)).set_input_scale(scale)
    likelihood = gpytorch.likelihoods.GaussianLikelihood().to(DT)
    params = list(kernel.parameters()) + list(likelihood.parameters())

    def step() -> float:
        for p in params:
            p.grad = None
        # exact_mll adds the noise to the diagonal itself (same value as K + noise * I).
        loss = -exact_mll(kernel(z).to_dense(), y, likelihood.noise)
        loss.backward()
        return float(loss.detach())

    return step


class StockGP(gpytorch.models.ExactGP):
    def __init__(self, z: torch.Tensor, y: torch.Tensor, likelihood) -> None:
        super().__init__(z, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()  # ours has no mean either
        self.covar_module = (
            gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=8) * gpytorch.kernels.PeriodicKernel()
            )
            + gpytorch.kernels.LinearKernel()
        )

    def forward(self, z: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))


def stock_step_factory(z: torch.Tensor, y: torch.Tensor) -> Callable[[], float]:
    likelihood = gpytorch.likelihoods.GaussianLikelihood()
    model = StockGP(z, y, likelihood).to(DT)
    model.train()
    likelihood.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)

    def step() -> float:
        model.zero_grad(set_to_none=True)
        loss = -mll(model(z), y)
        loss.backward()
        return float(loss.detach())

    return step


def time_steps(step: Callable[[], float], repeats: int) -> tuple[list[float], list[float], float]:
    """Wall-clock and process-CPU seconds of ``repeats`` calls, and the last loss.

    CPU time is reported too: on a shared machine wall time also measures the other users,
    while with ``--threads 1`` the process CPU time is close to the step's own cost.
    """
    wall, cpu, loss = [], [], float("nan")
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        loss = step()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return wall, cpu, loss


def _fmt(wall: list[float], cpu: list[float]) -> str:
    runs = ", ".join(f"{t:.3f}" for t in wall)
    return f"median {statistics.median(wall):.3f} s wall (runs {runs}), {statistics.median(cpu):.3f} s CPU"


def full_training() -> str:
    """One ``scripts/train.py`` run with its defaults (twin paper grid, N = 3600), timed."""
    import tempfile
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from napas_gpt.config import register_all
    from napas_gpt.export.training_run import train_and_export

    conf = Path(__file__).resolve().parents[1] / "conf"
    register_all()
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["train.progress=false"])
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        m = train_and_export(cfg, out)
        wall = time.perf_counter() - t0
    return (
        f"full training ({m['kernel']}, N={m['n_train']}): fit {m['fit_seconds']:.1f} s "
        f"(run incl. data {wall:.1f} s), {m['warm_start_iterations']} warm-start + "
        f"{m['iterations']} full-size Adam steps, converged={m['converged']}, "
        f"held-out BFR {m['bfr_val']:.2f} % (target: fit <= 120 s)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3600, help="training points (default 3600)")
    parser.add_argument("--repeats", type=int, default=3, help="timed steps for ours (default 3)")
    parser.add_argument(
        "--stock-repeats", type=int, default=2, help="timed steps per stock variant (default 2)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads", type=int, default=None, help="torch intra-op threads (default: torch's)"
    )
    parser.add_argument(
        "--full-training",
        action="store_true",
        help="also time a whole training to convergence (conf/train.yaml defaults, twin paper grid)",
    )
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    print(
        f"bench_gp: N={args.n} D=8 float64 | torch {torch.__version__} gpytorch "
        f"{gpytorch.__version__} | {torch.get_num_threads()} threads | {platform.machine()} | "
        f"load avg {os.getloadavg()[0]:.2f}"
    )
    z, scale, y = make_inputs(args.n, args.seed)

    # Warm up both code paths on a small problem (lazy initialisation, allocator) so the
    # timed runs measure the step alone.
    zw, sw, yw = make_inputs(64, args.seed + 1)
    ours_step_factory(zw, sw, yw)()
    stock_step_factory(zw, yw)()

    ours_w, ours_c, ours_loss = time_steps(ours_step_factory(z, scale, y), args.repeats)
    print(
        f"ours  (dense Cholesky, custom backward)       : {_fmt(ours_w, ours_c)}, loss {ours_loss:.6f}"
    )

    stock_w, stock_c, stock_loss = time_steps(stock_step_factory(z, y), args.stock_repeats)
    print(
        f"stock (gpytorch defaults, CG/Lanczos)         : {_fmt(stock_w, stock_c)}, loss {stock_loss:.6f}"
    )

    with gpytorch.settings.max_cholesky_size(10**5):
        chol_w, chol_c, chol_loss = time_steps(stock_step_factory(z, y), args.stock_repeats)
    print(
        f"stock (max_cholesky_size=1e5, dense Cholesky) : {_fmt(chol_w, chol_c)}, loss {chol_loss:.6f}"
    )
    # The two kernels are parametrised differently, so the losses are close, not equal.
    if args.full_training:
        print(full_training())
    print(f"load avg at end: {os.getloadavg()[0]:.2f}")

    med = statistics.median
    print(f"CPU-time ratio ours/stock: {med(ours_c) / med(stock_c):.4f}")
    print(f"ratio ours/stock-cholesky: {med(ours_w) / med(chol_w):.4f}")
    print(f"ratio ours/stock: {med(ours_w) / med(stock_w):.4f}")


if __name__ == "__main__":
    main()
