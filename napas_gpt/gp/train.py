"""Training of the GP hyperparameters: Adam on the exact marginal likelihood.

Convergence: stop when the loss (negative log marginal likelihood per point) improved by
less than ``tol`` over the last ``window`` iterations, or at ``max_iter``. Seeds, a progress
bar, safe checkpoints (state dict + config, ``torch.load(weights_only=True)``), and a NaN
loss stops training with a clear error while the last good checkpoint stays on disk.

On a GPU (``device=cuda``) the model, its data and the last good state stay on the device;
each iteration reads one scalar to the host, the loss the stop rule and the NaN check need
(plus one for the Cholesky's success flag); only a checkpoint (every ``checkpoint_every``
iterations) copies the state dict to the host.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from napas_gpt import __version__
from napas_gpt.errors import NapasError, nonnegative_number, positive_number, whole_number
from napas_gpt.gp.models import DTYPE, DisturbanceGP
from napas_gpt.io import atomic_path, first_line
from napas_gpt.progress import progress_bar

#: Initialisations of the hyperparameters before Adam (``train.init``).
INIT_METHODS: tuple[str, ...] = ("physics", "default")

# 2: RBF lengthscales / outputscale on the log scale (raw values of format 1 differ).
CHECKPOINT_FORMAT = 2


@dataclass
class TrainConfig:
    """Adam on the exact marginal likelihood (``conf/train/adam.yaml`` selects these
    defaults through Hydra's ConfigStore, :func:`napas_gpt.gp.config.register_configs`).

    ``lr``: Adam step size; at most ``max_iter`` iterations, at least ``min_iter``; converged when the NLL/N improved by less than ``tol``
    over ``window`` iterations. ``checkpoint_every``: iterations between checkpoints.
    ``init``: where Adam starts, one of :data:`INIT_METHODS`: ``physics`` (the spatial-FFT
    pitch as the period, x-y lengthscales on the pitch scale, see
    :meth:`~napas_gpt.gp.models.DisturbanceGP.initialize_from_physics`; the likelihood is
    multimodal, so this picks the physical optimum) or ``default`` (gpytorch's raw
    parameters at 0, no FFT: the ablation's check of what an uninformed start finds).
    """

    lr: float = 0.05
    max_iter: int = 150
    min_iter: int = 15
    window: int = 10
    tol: float = 2e-4
    seed: int = 0
    device: str = "cpu"
    progress: bool = True
    checkpoint_every: int = 10
    #: First optimise on a random subset of this many points (0 = off), or on nested
    #: subsets of increasing size (a list). The likelihood surface of a 1000-point subset
    #: has its optimum close to the full one at a tenth of the cost per step, so the
    #: expensive full-size steps only polish.
    #: (Typed ``Any`` for OmegaConf, which has no int-or-list type; checked by
    #: :func:`warm_start_stages`.)
    warm_start_points: Any = field(default_factory=lambda: [1000, 2000])
    #: Adam iterations per warm-start stage (each stops earlier once converged). Each
    #: stage starts a fresh Adam: carried moments were measured to slow the next stage
    #: (the second moments of the early, large gradients keep the steps small).
    warm_start_max_iter: int = 200
    init: str = "physics"


@dataclass
class TrainResult:
    iterations: int
    converged: bool
    nll: float
    fit_seconds: float
    history: list[float] = field(default_factory=list)
    warm_start_iterations: int = 0


def check_train_config(cfg: TrainConfig | Any) -> None:
    """One-line NapasErrors naming the ``train.*`` key for settings Adam cannot run with
    (a step of 0 would "converge" on the untrained model and report its BFR)."""
    where = "train"
    positive_number(cfg.lr, "lr", where)
    if whole_number(cfg.max_iter, "max_iter", where) < 1:
        raise NapasError(f"{where}: max_iter must be >= 1 iteration, got {cfg.max_iter}")
    whole_number(cfg.min_iter, "min_iter", where)  # above max_iter: max_iter iterations
    if whole_number(cfg.window, "window", where) < 1:
        raise NapasError(f"{where}: window must be >= 1 iteration, got {cfg.window}")
    nonnegative_number(cfg.tol, "tol", where)
    whole_number(cfg.checkpoint_every, "checkpoint_every (0: off)", where)
    whole_number(cfg.seed, "seed", where)
    if whole_number(cfg.warm_start_max_iter, "warm_start_max_iter", where) < 1:
        raise NapasError(
            f"{where}: warm_start_max_iter must be >= 1, got {cfg.warm_start_max_iter}"
        )


def resolve_device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise NapasError(
            f"train.device={name!r} is not a torch device (cpu, cuda, cuda:1, ...)"
        ) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise NapasError(
            f"train.device={name} but CUDA is not available on this machine (use train.device=cpu)"
        )
    return dev


def train_exact(
    model: DisturbanceGP,
    cfg: TrainConfig,
    *,
    checkpoint_path: str | Path | None = None,
    extra: dict[str, Any] | None = None,
) -> TrainResult:
    """Maximise the exact marginal likelihood of ``model`` with Adam (in place).

    With ``cfg.warm_start_points`` > 0 (or a list of sizes) and a larger training set,
    Adam first runs on seeded random nested subsets, then continues on all points from
    there.
    """
    check_train_config(cfg)
    n = model.train_z.shape[0]
    t0 = time.perf_counter()
    warm_iters = 0
    stages = warm_start_stages(cfg.warm_start_points, n)
    if stages:
        # Nested subsets: one seeded permutation, each stage a prefix of it.
        g = torch.Generator().manual_seed(cfg.seed)
        order = torch.randperm(n, generator=g)
        z_all, y_all = model.train_z, model.train_y_centered
        try:
            for size in stages:
                idx = order[:size].sort().values
                model.set_train_data(z_all[idx], y_all[idx], strict=False)
                warm = _adam(
                    model, replace(cfg, max_iter=cfg.warm_start_max_iter), None, extra, "warm start"
                )
                warm_iters += warm.iterations
        finally:
            model.set_train_data(z_all, y_all, strict=False)
    result = _adam(model, cfg, checkpoint_path, extra, "train")
    result.fit_seconds = time.perf_counter() - t0
    result.warm_start_iterations = warm_iters
    return result


def warm_start_stages(points: int | list[int] | tuple[int, ...], n: int) -> list[int]:
    """The warm-start subset sizes below ``n``, increasing (``0`` or ``[]``: none)."""
    sizes = [points] if isinstance(points, (int, float, str)) else list(points)
    for size in sizes:
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise NapasError(
                f"train.warm_start_points must be a non-negative integer or a list of them, got {points!r}"
            )
    return sorted({s for s in sizes if 0 < s < n})


def _adam(
    model: DisturbanceGP,
    cfg: TrainConfig,
    checkpoint_path: str | Path | None,
    extra: dict[str, Any] | None,
    label: str,
) -> TrainResult:
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    model.to(device)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history: list[float] = []
    last_good = {k: v.detach().clone() for k, v in model.state_dict().items()}
    t0 = time.perf_counter()
    converged = False
    bar = progress_bar(
        range(cfg.max_iter),
        desc=f"{label} {model.kernel_name} (N={model.train_z.shape[0]})",
        enabled=cfg.progress,
    )
    for it in bar:
        opt.zero_grad(set_to_none=True)
        try:
            loss = -model.marginal_log_likelihood()
        except NapasError:
            if it == 0:  # the start itself: the data (or its scaling) is the problem
                raise
            loss = torch.tensor(math.nan)  # a step into a non-PD covariance: diverged
        value = float(loss.detach())
        if not math.isfinite(value):
            model.load_state_dict(last_good)
            if checkpoint_path is not None:
                save_checkpoint(model, checkpoint_path, extra=extra)
            where = f"; last good checkpoint kept at {checkpoint_path}" if checkpoint_path else ""
            raise NapasError(
                f"training diverged: loss is {value} at iteration {it}{where} (try a smaller train.lr)"
            )
        history.append(value)
        last_good = {k: v.detach().clone() for k, v in model.state_dict().items()}
        # Checkpoint the state just evaluated (finite), not the one Adam steps to next.
        if (
            checkpoint_path is not None
            and cfg.checkpoint_every
            and (it + 1) % cfg.checkpoint_every == 0
        ):
            save_checkpoint(model, checkpoint_path, extra=extra)
        loss.backward()
        opt.step()
        bar.set_postfix(nll=f"{value:.4f}", refresh=False)
        if (
            it + 1 >= max(cfg.min_iter, cfg.window + 1)
            and history[-cfg.window - 1] - value < cfg.tol
        ):
            converged = True
            break
    bar.close()
    # Adam took one more step after the last evaluated loss; report the final state honestly.
    with torch.no_grad():
        try:
            final = float(-model.marginal_log_likelihood())
        except NapasError:
            final = math.nan
    if not math.isfinite(final):
        model.load_state_dict(last_good)
        final = history[-1]
    if checkpoint_path is not None:
        save_checkpoint(model, checkpoint_path, extra=extra)
    return TrainResult(len(history), converged, final, time.perf_counter() - t0, history)


def save_checkpoint(
    model: DisturbanceGP, path: str | Path, *, extra: dict[str, Any] | None = None
) -> Path:
    """State dict + what it takes to rebuild the model; tensors and plain types only."""
    train_w = model.train_z * model.input_scale + model.input_mean
    payload = {
        "format": CHECKPOINT_FORMAT,
        "package_version": __version__,
        "kernel": model.kernel_name,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "train_w": train_w.detach().cpu(),
        "train_y": (model.train_y_centered + model.output_mean).detach().cpu(),
        "extra": extra or {},
    }
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | Path) -> tuple[DisturbanceGP, dict[str, Any]]:
    """Rebuild a :class:`DisturbanceGP` from a checkpoint (never unpickles code)."""
    path = Path(path)
    if not path.exists():
        raise NapasError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise NapasError(
            f"{path}: not a readable napas_gpt checkpoint ({first_line(err)})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise NapasError(
            f"{path}: unsupported checkpoint format {payload.get('format') if isinstance(payload, dict) else '?'}"
        )
    model = DisturbanceGP(
        payload["train_w"].to(DTYPE), payload["train_y"].to(DTYPE), payload["kernel"]
    )
    model.load_state_dict(payload["state_dict"])
    model.rbf.set_input_scale(model.input_scale)
    return model, payload.get("extra", {})
