"""Figures of the gap report (``gap_time``, ``gap_heldout``, ``gap_spectrum``, ``gap_xy_map``,
``gap_ranking``, ``gap_discrepancy``), each written atomically as PNG by
:func:`napas_gpt.gap.report.write_report`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.patches import Patch

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.signals import mask_to_runs
from napas_gpt.gap.core import GapReport
from napas_gpt.gap.noise import segment_psd
from napas_gpt.report.figures import plt, save_figure

__all__ = [
    "plot_discrepancy",
    "plot_gap_time",
    "plot_heldout",
    "plot_ranking",
    "plot_spectrum",
    "plot_xy_map",
]

_PHASE_COLORS = {1: "#f4c7a1", 2: "#b8d8ba", 3: "#c9d4f0"}


def _shade_phases(ax: Any, t: np.ndarray, phase: np.ndarray) -> None:
    for label, color in _PHASE_COLORS.items():
        for a, b in mask_to_runs(phase == label):
            ax.axvspan(t[a], t[min(b, len(t) - 1)], color=color, alpha=0.5, lw=0)


def _phase_legend(ax: Any) -> None:
    handles = [
        Patch(color=_PHASE_COLORS[1], label="accelerating"),
        Patch(color=_PHASE_COLORS[2], label="constant velocity"),
        Patch(color=_PHASE_COLORS[3], label="settling"),
    ]
    ax.legend(handles=handles, loc="upper right", fontsize=7, ncol=3)


def plot_gap_time(report: GapReport, path: str | Path) -> Path:
    """Equivalent-force gap (x, y, z) and z error gap against time, phases shaded."""
    arr = report.arrays
    t, phase = arr["t_real"], arr["phase_real"]
    fig, axes = plt.subplots(4, 1, figsize=(9.0, 8.0), sharex=True)
    for ax, i in zip(axes[:3], (0, 1, 2)):
        _shade_phases(ax, t, phase)
        ax.plot(t, arr["force_display_real"][:, i], lw=0.7, color="k")
        ax.set_ylabel(f"f_eq {AXIS_NAMES[i]} [N]")
    _shade_phases(axes[3], t, phase)
    axes[3].plot(t, arr["error_real"][:, 2] * 1e6, lw=0.7, color="C3")
    axes[3].set(ylabel="e_real - e_sim, z [um]", xlabel="t [s]")
    axes[0].set_title(
        f"sim-to-real gap (equivalent force, < {report.details.get('display_lowpass_hz', 100):g} Hz)"
        f" - top effect: {report.top_effect}"
    )
    _phase_legend(axes[0])
    return save_figure(fig, path)


def plot_heldout(report: GapReport, path: str | Path) -> Path:
    """Held-out gap before and after adding the selected effects."""
    arr = report.arrays
    t, phase = arr["t_held"], arr["phase_held"]
    fig, axes = plt.subplots(3, 1, figsize=(9.0, 6.5), sharex=True)
    for ax, i in zip(axes, (0, 1, 2)):
        _shade_phases(ax, t, phase)
        ax.plot(t, arr["force_held_before"][:, i], lw=0.7, color="k", label="before")
        if arr["has_after"]:
            ax.plot(t, arr["force_held_after"][:, i], lw=0.7, color="C2", label="after")
        ax.set_ylabel(f"f_eq {AXIS_NAMES[i]} [N]")
    axes[0].legend(loc="upper left", fontsize=7)
    axes[0].set_title(
        f"held-out gap before / after adding {', '.join(report.selected) or 'nothing'} "
        f"(shrink {report.shrink_pct:.0f} %)"
        if math.isfinite(report.shrink_pct)
        else "(shrink not computable)"
    )
    axes[-1].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_spectrum(report: GapReport, path: str | Path) -> Path:
    """PSD of the equivalent force per axis with the noise model, and its cumulative excess."""
    arr = report.arrays
    noise = arr["noise"]
    fs = arr["fs"]
    x = np.nan_to_num(arr["force_real"])
    nper = int(
        min(2 ** int(math.log2(max(fs * 4, 64))), max(b - a for a, b in arr["segments_real"]))
    )
    nper = 2 ** int(math.log2(nper))
    f, p = segment_psd(x, arr["segments_real"], fs, nper)
    model = noise.psd(f)
    fig, axes = plt.subplots(2, 1, figsize=(8.0, 7.0), sharex=True)
    for i in (0, 1, 2):
        axes[0].loglog(f[1:], p[1:, i], lw=0.8, label=f"{AXIS_NAMES[i]}", color=f"C{i}")
        axes[0].loglog(f[1:], model[1:, i], lw=0.8, ls="--", color=f"C{i}")
        excess = np.maximum(p[:, i] - model[:, i], 0.0)
        cum = np.cumsum(excess) * (f[1] - f[0])
        if cum[-1] > 0 and AXIS_NAMES[i] in report.details.get("gap_present_axes", []):
            axes[1].semilogx(f[1:], cum[1:] / cum[-1], color=f"C{i}", label=AXIS_NAMES[i])
    axes[0].set(ylabel="PSD of f_eq [N^2/Hz]", title="gap spectrum (dashed: noise floor model)")
    axes[0].legend(fontsize=8)
    axes[1].set(
        xlabel="f [Hz]",
        ylabel="cumulative excess over noise",
        ylim=(0, 1.05),
        title="axes with a gap above the noise floor",
    )
    for edge in (1, 5, 20, 100):
        for ax in axes:
            ax.axvline(edge, color="0.7", lw=0.6)
    return save_figure(fig, path)


def plot_xy_map(report: GapReport, path: str | Path) -> Path:
    """Binned x-y map of the z equivalent-force gap."""
    space = report.localization["by_space"]
    fig, ax = plt.subplots(figsize=(5.6, 4.8))
    if space["x"]:
        values = np.array(
            [[np.nan if v is None else v for v in row] for row in space["mean"]], dtype=float
        )
        lim = float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 1.0
        im = ax.pcolormesh(
            np.asarray(space["x"]) * 1e3,
            np.asarray(space["y"]) * 1e3,
            values,
            shading="nearest",
            cmap="RdBu_r",
            vmin=-lim,
            vmax=lim,
        )
        fig.colorbar(im, ax=ax, label=f"mean f_eq {space['axis']} [N]")
    ax.set(
        xlabel="x [mm]",
        ylabel="y [mm]",
        aspect="equal",
        title=f"gap map, {space['bin_size'] * 1e3:g} mm bins",
    )
    return save_figure(fig, path)


def plot_ranking(report: GapReport, path: str | Path) -> Path:
    """Bar chart: share of the held-out gap each candidate explains alone."""
    rows = report.ranking
    fig, ax = plt.subplots(figsize=(7.0, 0.45 * len(rows) + 1.5))
    names = [r["effect"] for r in rows][::-1]
    vals = [max(r["explained_heldout_pct"], -20.0) for r in rows][::-1]
    colors = [
        "C2" if n in report.selected else ("C0" if r["significant"] else "0.6")
        for n, r in zip(names, rows[::-1])
    ]
    ax.barh(names, vals, color=colors)
    for y, v in enumerate(vals):
        ax.text(max(v, 0) + 1, y, f"{v:.1f} %", va="center", fontsize=8)
    ax.axvline(0, color="k", lw=0.6)
    ax.set(
        xlabel="held-out gap explained above the noise floor [%]",
        title=f"candidate ranking - top: {report.top_effect}",
        xlim=(min(-5.0, min(vals) - 5), 115),
    )
    return save_figure(fig, path)


def plot_discrepancy(report: GapReport, path: str | Path) -> Path:
    """Bar chart: relevance of each motion signal in the discrepancy GP, per axis."""
    fits = report.details["discrepancy"]["fits"]
    fig, axes = plt.subplots(1, len(fits), figsize=(3.2 * len(fits) + 1.0, 4.0), squeeze=False)
    for ax, (axis, fit) in zip(axes[0], fits.items()):
        names = list(fit["relevance"])[::-1]
        ax.barh(names, [fit["relevance"][n] for n in names], color="C0")
        ax.set(
            xlabel="relevance (normalised inverse lengthscale)",
            title=f"{axis}: {fit['explained_pct']:.0f} % explained",
        )
    fig.suptitle("where the unexplained gap lives (discrepancy GP)")
    return save_figure(fig, path)
