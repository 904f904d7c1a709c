"""Figures an engineer would rather look at than read. All written atomically as PNG."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from napas_gpt.data.spatial import ForceMap, Spectrum  # noqa: E402
from napas_gpt.io import atomic_path  # noqa: E402


def save_figure(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def plot_force_maps(maps: Sequence[ForceMap], labels: Sequence[str], path: str | Path) -> Path:
    """Paper Fig. 3: settled z force disturbance on the x-y grid, one panel per repetition."""
    vmin = min(float(np.nanmin(m.values)) for m in maps)
    vmax = max(float(np.nanmax(m.values)) for m in maps)
    fig, axes = plt.subplots(1, len(maps), figsize=(5.2 * len(maps), 4.4), squeeze=False)
    im = None
    for ax, m, lab in zip(axes[0], maps, labels):
        im = ax.pcolormesh(
            m.x * 1e3, m.y * 1e3, m.values, shading="nearest", cmap="RdBu_r", vmin=vmin, vmax=vmax
        )
        ax.set(title=lab, xlabel="x_T^M [mm]", ylabel="y_T^M [mm]", aspect="equal")
    fig.colorbar(im, ax=axes[0].tolist(), label="y = F_z,ff - F_z [N]")
    return save_figure(fig, path)


def plot_spectrum(spec: Spectrum, path: str | Path, *, fmax: float = 150.0) -> Path:
    """Paper Fig. 4: amplitude of the 2D spatial FFT, dominant pitch marked."""
    fig, ax = plt.subplots(figsize=(5.6, 4.6))
    sx = np.abs(spec.fx) <= fmax
    sy = np.abs(spec.fy) <= fmax
    im = ax.pcolormesh(
        spec.fx[sx], spec.fy[sy], spec.amplitude[np.ix_(sy, sx)], shading="nearest", cmap="viridis"
    )
    fx, fy = spec.dominant_frequency
    ax.plot(
        [fx], [fy], "r+", ms=14, mew=2, label=f"peak: period {spec.dominant_period * 1e3:.2f} mm"
    )
    r = 1.0 / spec.dominant_period
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(r * np.cos(t), r * np.sin(t), "w--", lw=0.8)
    ax.set(
        xlabel="spatial frequency f_x [1/m]",
        ylabel="f_y [1/m]",
        title="2D spatial FFT of the force map",
        aspect="equal",
    )
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(im, ax=ax, label="amplitude [N]")
    return save_figure(fig, path)


def plot_ablation(
    rows: Sequence[dict[str, Any]], path: str | Path, *, ceiling: float | None = None
) -> Path:
    """Bar chart of held-out BFR per kernel (paper Table 1), with the noise ceiling."""
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    names = [f"{r['kernel']}\n({r['model']})" for r in rows]
    vals = [r["bfr_val"] for r in rows]
    bars = ax.bar(names, vals, color=["#4C72B0", "#55A868", "#C44E52", "#8172B2"][: len(rows)])
    for b, v in zip(bars, vals):
        ax.text(b.get_x() + b.get_width() / 2, v + 0.5, f"{v:.2f}", ha="center", fontsize=9)
    if ceiling is not None and np.isfinite(ceiling):
        ax.axhline(ceiling, color="k", ls="--", lw=1, label=f"noise ceiling {ceiling:.1f} %")
        ax.legend(loc="lower right", fontsize=8)
    ax.set(
        ylabel="BFR on held-out repetition [%]",
        ylim=(max(0.0, min(vals) - 15), 100),
        title="Kernel ablation",
    )
    return save_figure(fig, path)


def plot_bfr_vs_training_size(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Held-out BFR against the number of training points, one line per kernel."""
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for kernel in dict.fromkeys(r["kernel"] for r in rows):
        pts = sorted((r["n_train"], r["bfr_val"]) for r in rows if r["kernel"] == kernel)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=kernel)
    sizes = sorted({int(r["n_train"]) for r in rows})
    ax.set(
        xscale="log",
        xlabel="training points N",
        ylabel="BFR on held-out repetition [%]",
        title="Kernel ablation against training-set size",
    )
    # Ticks at the measured sizes only: log-scale minor labels overlap.
    ax.set_xticks(sizes, [str(n) for n in sizes])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_bfr_vs_inducing(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Held-out BFR against the number of inducing points M, one line per selection method."""
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for method in sorted({r["selection"] for r in rows}):
        pts = sorted((r["num_inducing"], r["bfr_val"]) for r in rows if r["selection"] == method)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=method)
    exact = [r["bfr_exact"] for r in rows if r.get("bfr_exact") is not None]
    if exact:
        ax.axhline(exact[0], color="k", ls="--", lw=1, label=f"exact GP ({exact[0]:.1f} %)")
        ax.axhline(exact[0] - 3.0, color="grey", ls=":", lw=1, label="exact - 3 points")
    ax.set(
        xscale="log",
        xlabel="number of SR points M",
        ylabel="BFR on held-out repetition [%]",
        title="Subset of Regressors",
    )
    ax.set_xticks(sorted({r["num_inducing"] for r in rows}))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.legend(fontsize=8)
    return save_figure(fig, path)
