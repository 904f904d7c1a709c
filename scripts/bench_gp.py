"""Time one GP marginal-likelihood step (forward + backward): ours vs stock gpytorch.

Both sides see the same N x 8 float64 inputs (x, y uniform in [0.01, 0.1] m, six pose
inputs ~1e-5 noise, standardised like the model does) and the same random targets, with
default hyperparameters:

* ours:  ``build_kernel("linear_rbf_periodic")`` -> dense K + noise -> :func:`exact_mll`
  (dense Cholesky, custom backward);
* stock: ``ScaleKernel(RBFKernel(ard_num_dims=8) * PeriodicKernel()) + LinearKernel()`` in a
  plain ``ExactGP`` with ``ExactMarginalLogLikelihood``, default gpytorch settings (CG /
  Lanczos above N = 800), and as a secondary line with ``max_cholesky_size(10**5)``.

The last output line is ``ratio ours/stock: <value>`` (median ours / median stock-default).

    python scripts/bench_gp.py              # full size, N = 3600
    python scripts/bench_gp.py --n 300 --repeats 2 --stock-repeats 1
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
    eye = torch.eye(z.shape[0], dtype=DT)

    def step() -> float:
        for p in params:
            p.grad = None
        K = kernel(z).to_dense() + likelihood.noise.reshape(()) * eye
        loss = -exact_mll(K, y)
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


def time_steps(step: Callable[[], float], repeats: int) -> tuple[list[float], float]:
    times, loss = [], float("nan")
    for _ in range(repeats):
        t0 = time.perf_counter()
        loss = step()
        times.append(time.perf_counter() - t0)
    return times, loss


def _fmt(times: list[float]) -> str:
    return (
        f"median {statistics.median(times):7.3f} s  (runs: {', '.join(f'{t:.3f}' for t in times)})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3600, help="training points (default 3600)")
    parser.add_argument("--repeats", type=int, default=3, help="timed steps for ours (default 3)")
    parser.add_argument(
        "--stock-repeats", type=int, default=2, help="timed steps per stock variant (default 2)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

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

    ours_times, ours_loss = time_steps(ours_step_factory(z, scale, y), args.repeats)
    print(
        f"ours  (dense Cholesky, custom backward)      : {_fmt(ours_times)}  loss {ours_loss:.6f}"
    )

    stock_times, stock_loss = time_steps(stock_step_factory(z, y), args.stock_repeats)
    print(
        f"stock (gpytorch defaults, CG/Lanczos)        : {_fmt(stock_times)}  loss {stock_loss:.6f}"
    )

    with gpytorch.settings.max_cholesky_size(10**5):
        chol_times, chol_loss = time_steps(stock_step_factory(z, y), args.stock_repeats)
    print(
        f"stock (max_cholesky_size=1e5, dense Cholesky): {_fmt(chol_times)}  loss {chol_loss:.6f}"
    )
    # ours and stock-Cholesky evaluate the same exact objective at the same initial values
    # (kernels differ in parametrisation, so the losses are close but not identical).
    print(f"load avg at end: {os.getloadavg()[0]:.2f}")

    ours, stock, chol = (statistics.median(t) for t in (ours_times, stock_times, chol_times))
    print(f"ratio ours/stock-cholesky: {ours / chol:.4f}")
    print(f"ratio ours/stock: {ours / stock:.4f}")


if __name__ == "__main__":
    main()
