"""The main job (``scripts/reproduce.py``): the paper's pipeline end to end on the twin.

Sections 1-5 here; section 6 in :mod:`napas_gpt.validation_report`, section 7 in
:mod:`napas_gpt.gap_demo_report`.

twin grid experiment -> dataset file -> spatial FFT -> kernel ablation (paper Table 1, from
the physics and from gpytorch's default start) -> SR predictors (paper Section 4) -> export
-> closed-loop validation on the machine preset ``validation.twin`` (paper Tables 2-3: the
deployed GP and the predictor class the paper flew, ``validation.paper_predictor``) -> a
sim-to-real gap diagnosis on the twin, its effects compensated and flown again ->
report.md with tables and figures in the run directory.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from napas_gpt.constants import PAPER_FLOWN_BFR, PAPER_TABLE1_BFR
from napas_gpt.data.dataset import GridDataset, save_dataset
from napas_gpt.data.spatial import force_map, spatial_spectrum
from napas_gpt.data.statistics import repeat_deviation
from napas_gpt.errors import NapasError
from napas_gpt.export.pipeline import export_all
from napas_gpt.export.training_run import train_and_export
from napas_gpt.gap_demo_report import gap_section
from napas_gpt.gp.ablation import init_ablation, init_ablation_table
from napas_gpt.io import atomic_write_json
from napas_gpt.report import figures
from napas_gpt.report.markdown import Report
from napas_gpt.report.tables import markdown_table, write_tables
from napas_gpt.twin.source import dataset_from_config
from napas_gpt.validation_report import simulation_section, validation_diagnosis

ABLATION_COLUMNS = (
    "kernel",
    "model",
    "n_train",
    "n_hyper",
    "bfr_val",
    "bfr_ceiling",
    "rmse_val",
    "nll",
    "fit_seconds",
    "iterations",
)


def _with_overrides(cfg: DictConfig, overrides: dict[str, Any]) -> DictConfig:
    """A copy of Hydra's (struct-locked) config with ``overrides`` merged in, new keys allowed."""
    base = cfg.copy()
    OmegaConf.set_struct(base, False)
    return OmegaConf.merge(base, overrides)


def _twin_truth(ds: GridDataset) -> dict[str, Any]:
    return ds.meta.get("twin_ground_truth", {}) if isinstance(ds.meta, dict) else {}


def data_section(report: Report, ds: GridDataset, out: Path) -> dict[str, Any]:
    exps = ds.experiments.tolist()
    mads = [repeat_deviation(ds, a, b) for a, b in itertools.combinations(exps, 2)]
    y_std = float(np.std(ds.y))
    fz_ff = float(np.mean(ds.fz_ff))
    truth = _twin_truth(ds)
    lines = [
        f"- dataset: `{ds.source}`, {len(ds)} points, {len(exps)} repetitions of the x-y grid",
        f"- disturbance y = fz_ff - fz: std {y_std:.2f} N, range [{ds.y.min():.2f}, {ds.y.max():.2f}] N",
        f"- mean absolute deviation between two repetitions of the same grid: {np.mean(mads):.3f} N "
        f"(pairs: min {min(mads):.3f}, max {max(mads):.3f}); paper: 0.46 N",
        f"- that is {100 * np.mean(mads) / fz_ff:.2f} % of the mass feedforward m g = {fz_ff:.1f} N (paper: ~0.5 %)",
    ]
    if truth:
        lines.append(
            f"- twin force measurement noise (ground truth, not used by any tool): {truth.get('force_noise')} N"
        )
    report.section("1. Grid experiment (paper Section 3.1)", "\n".join(lines))
    pair = exps[:2] if len(exps) > 1 else exps[:1] * 2
    maps = [force_map(ds, e) for e in pair]
    figures.plot_force_maps(maps, [f"repetition {e}" for e in pair], out / "fig_force_maps.png")
    report.figure(
        out / "fig_force_maps.png",
        "Fig. 3 analogue: two repetitions of the settled z disturbance on the grid",
    )
    spec = spatial_spectrum(maps[0])
    periods = [spatial_spectrum(force_map(ds, e)).dominant_period for e in exps]
    figures.plot_spectrum(spec, out / "fig_spectrum.png")
    eff = truth.get("effects", {}).get("magnet_pitch_ripple") if truth else None
    true_pitch = float(eff["pitch"]) if eff and eff.get("enabled") else None
    text = (
        f"Dominant spatial period from the 2D FFT (plane-detrended, Hann window, 16x zero padding): "
        f"**{np.median(periods) * 1e3:.2f} mm** (median over repetitions; per repetition "
        f"{', '.join(f'{p * 1e3:.2f}' for p in periods)} mm). Paper: 2.5-3 cm."
    )
    if true_pitch:
        err = 100 * abs(np.median(periods) - true_pitch) / true_pitch
        text += f" The twin's magnet pitch is {true_pitch * 1e3:.2f} mm: error {err:.2f} % (requirement: within 5 %)."
    report.section("2. Spatial analysis (paper Fig. 4)", text)
    report.figure(out / "fig_spectrum.png", "Fig. 4 analogue: 2D spatial spectrum of the force map")
    return {
        "repeat_deviation_N": float(np.mean(mads)),
        "pitch_fft_m": float(np.median(periods)),
        "pitch_true_m": true_pitch,
        "y_std_N": y_std,
    }


KERNEL_TABLE_COLUMNS = (
    "kernel",
    "n_hyper",
    "bfr_val",
    "paper_bfr",
    "rmse_val",
    "nll",
    "fit_seconds",
    "iterations",
    "converged",
)


def _exact_run(
    cfg: DictConfig, data_path: Path, out: Path, kernel: str, n_train: int | None = None
) -> dict[str, Any]:
    """One exact GP of ``kernel`` (on ``n_train`` training points, default all), trained
    and exported into ``out/ablation/kernel=<kernel>[,n_train=<n>]``: its metrics row."""
    data = {"path": str(data_path)}
    name = f"kernel={kernel}"
    if n_train is not None:
        data["n_train"] = int(n_train)
        name += f",n_train={n_train}"
    run_cfg = OmegaConf.merge(
        cfg, {"kernel": {"name": kernel}, "data": data, "model": {"name": "exact"}}
    )
    return train_and_export(run_cfg, out / "ablation" / name)


def _true_ceiling(ds: GridDataset, val_experiment: Any) -> float | None:
    """The BFR ceiling 100 (1 - sigma_e / sigma_y) [%] on the held-out repetition with the
    twin's true measurement noise sigma_e (ground truth; None without it)."""
    truth = _twin_truth(ds)
    if not truth.get("force_noise"):
        return None
    val = ds.y[ds.experiment == val_experiment]
    return 100.0 * (1.0 - float(truth["force_noise"]) / float(np.std(val)))


def _kernel_comparison(
    rows: list[dict[str, Any]], true_ceiling: float | None, true_noise: Any
) -> str:
    """Report text: the full-size ablation beside paper Table 1, its noise ceilings, the
    best kernel and its margin over the plain RBF."""
    best = max(rows, key=lambda r: r["bfr_val"])
    by_kernel = {r["kernel"]: r for r in rows}
    table_rows = [{**r, "paper_bfr": PAPER_TABLE1_BFR.get(r["kernel"])} for r in rows]
    text = markdown_table(table_rows, KERNEL_TABLE_COLUMNS)
    text += (
        f"\nBFR ceiling 100 (1 - sigma_e / sigma_y) on the held-out repetition: "
        f"{rows[0]['bfr_ceiling']:.2f} % with sigma_e estimated from repetition differences "
        f"({rows[0]['noise_std_from_repetitions']:.3f} N; this also contains the pose-driven change between "
        f"repetitions, so it under-states the ceiling)"
    )
    if true_ceiling:
        text += f", {true_ceiling:.2f} % with the twin's true measurement noise {true_noise} N"
    text += (
        f".\n\nBest kernel: **{best['kernel']}** at {best['bfr_val']:.2f} % "
        f"(N={best['n_train']}). The held-out repetition has its own air-mount offsets, so a "
        "model must carry what it learned across pose offsets."
    )
    if "rbf" in by_kernel and best["kernel"] != "rbf":
        margin = best["bfr_val"] - by_kernel["rbf"]["bfr_val"]
        text += (
            f" Margin over the plain RBF: {margin:.2f} points at N={best['n_train']} "
            "(paper: 8.2 points on the machine)."
        )
    return text


def _bfr_by_size_table(rows: list[dict[str, Any]], small_rows: list[dict[str, Any]]) -> str:
    """Markdown: the held-out BFR [%] of each kernel of the full-size ``rows`` (a row) at
    each training-set size N of them and ``small_rows`` (a column; ``-``: not run)."""
    kernels = dict.fromkeys(r["kernel"] for r in rows)
    rows = rows + small_rows
    sizes = sorted({r["n_train"] for r in rows})
    table = {k: {r["n_train"]: r["bfr_val"] for r in rows if r["kernel"] == k} for k in kernels}
    text = "\n\n| kernel | " + " | ".join(f"BFR % at N={n}" for n in sizes) + " |\n"
    text += "|---|" + "---:|" * len(sizes) + "\n"
    for k, vals in table.items():
        text += (
            f"| {k} | " + " | ".join(f"{vals[n]:.2f}" if n in vals else "-" for n in sizes) + " |\n"
        )
    return text


def _why_the_kernels_differ(rows: list[dict[str, Any]]) -> str:
    """Report text: why the periodic kernel leads on the twin where the data are sparse,
    with the plain RBF's fitted lengthscales [mm] beside the FFT pitch [mm] where known."""
    by_kernel = {r["kernel"]: r for r in rows}
    rbf_scale = by_kernel.get("rbf", {}).get("hyperparameters", {}).get("rbf_lengthscale_physical")
    pitch = rows[0].get("pitch_fft_m")
    text = (
        "\nWhat makes the difference on the twin: its disturbance is dominated by the magnet-pitch "
        "ripple, whose amplitude the smooth magnet-inconsistency field modulates. RBF x Periodic "
        "describes exactly that (a periodic shape with a slowly varying amplitude) and shares the "
        "ripple's shape across all pitches of the stroke. A plain RBF has to resolve every period "
        "locally with a short lengthscale"
    )
    if rbf_scale and pitch:
        text += (
            f" (here {1e3 * rbf_scale[0]:.1f} / {1e3 * rbf_scale[1]:.1f} mm in x / y against a "
            f"{1e3 * pitch:.1f} mm pitch)"
        )
    return text + (
        ". On the paper's dense grid (2 mm step, ~13 points per pitch, five repetitions) it can, so at "
        "full size the kernels end up close; the periodic structure pays where the data are sparse "
        "(the table above: fewer training points). The twin is calibrated to the physics (pitch, "
        "amplitudes, noise, drift), not to the paper's ranking; on the machine other structure "
        "(e.g. a less regular field, measurement artefacts) evidently made the RBF's task harder. "
        "The linear term adds little because the tilt trend is small and an RBF also fits a linear "
        "trend over the stroke (as the paper observes)."
    )


def ablation_section(
    report: Report, cfg: DictConfig, data_path: Path, out: Path, ds: GridDataset
) -> list[dict[str, Any]]:
    """Paper Table 1 on the twin: an exact GP per ``ablation.kernels`` on the full training
    set and on each ``ablation.data_sizes`` N, then the ablation from gpytorch's default
    start (:func:`_init_sensitivity`): the report section, and the full-size rows."""
    rows = [_exact_run(cfg, data_path, out, kernel) for kernel in cfg.ablation.kernels]
    # The same kernels on fewer training points (same split, validation repetition).
    small_rows = [
        _exact_run(cfg, data_path, out, kernel, n_train)
        for n_train in cfg.ablation.get("data_sizes") or []
        for kernel in cfg.ablation.kernels
    ]
    write_tables(rows + small_rows, ABLATION_COLUMNS, out / "ablation_summary")
    true_ceiling = _true_ceiling(ds, rows[0]["val_experiment"])
    ceiling = true_ceiling or rows[0]["bfr_ceiling"]
    figures.plot_ablation(rows, out / "fig_ablation.png", ceiling=ceiling)
    text = _kernel_comparison(rows, true_ceiling, _twin_truth(ds).get("force_noise"))
    if small_rows:
        figures.plot_bfr_vs_training_size(rows + small_rows, out / "fig_ablation_size.png")
        text += _bfr_by_size_table(rows, small_rows)
    text += _why_the_kernels_differ(rows)
    text += _init_sensitivity(cfg, data_path, out, rows + small_rows)
    report.section("3. Kernel ablation (paper Table 1)", text)
    report.figure(out / "fig_ablation.png", "Held-out BFR per kernel (dashed: noise ceiling)")
    if small_rows:
        report.figure(
            out / "fig_ablation_size.png", "Held-out BFR per kernel against training-set size"
        )
    return rows


def _init_sensitivity(
    cfg: DictConfig, data_path: Path, out: Path, physics_rows: list[dict[str, Any]]
) -> str:
    """Report text: the ablation again from gpytorch's default start (``train.init=default``:
    no FFT period, no physics lengthscales) at each ``ablation.init_default_sizes`` N, beside
    the physics start and paper Table 1, and which start's table is closer to the paper
    (rms BFR difference over the kernels, and the periodic kernel's lead over the RBF)."""
    text = ""
    for n_train in cfg.ablation.get("init_default_sizes") or []:
        run_cfg = OmegaConf.merge(cfg, {"data": {"path": str(data_path), "n_train": int(n_train)}})
        existing = [{**r, "init": "physics"} for r in physics_rows if r["n_train"] == int(n_train)]
        rows = init_ablation(
            run_cfg,
            dataset_from_config(run_cfg),
            out / "ablation" / f"n_train={n_train}",
            list(cfg.ablation.kernels),
            existing=existing,
        )
        text += (
            f"\n\nSensitivity to the start (paper Table 1 beside both, N={n_train}, exact "
            f"models, {int(cfg.train.max_iter)} Adam steps at most):\n\n"
            + init_ablation_table(rows)
        )
        score = {}
        text += "\n"
        for init in dict.fromkeys(r["init"] for r in rows):
            bfr = {r["kernel"]: r["bfr_val"] for r in rows if r["init"] == init}
            common = [k for k in bfr if k in PAPER_TABLE1_BFR]
            rms = float(np.sqrt(np.mean([(bfr[k] - PAPER_TABLE1_BFR[k]) ** 2 for k in common])))
            lead = bfr.get("linear_rbf_periodic", np.nan) - bfr.get("rbf", np.nan)
            score[init] = rms
            text += (
                f"\n- init={init}: rms difference to Table 1 {rms:.1f} points; periodic kernel "
                f"{lead:+.1f} points over the RBF (paper "
                f"{PAPER_TABLE1_BFR['linear_rbf_periodic'] - PAPER_TABLE1_BFR['rbf']:+.1f})"
            )
        closer = min(score, key=score.get)
        text += (
            f"\n\nCloser to the paper's Table 1 at N={n_train}: **init={closer}** (by the rms "
            "difference). The default start has no pitch information: where it stops unconverged "
            "or its period drifts away from the 27 mm pitch, the periodic term adds nothing."
        )
    return text


SPARSE_COLUMNS = (
    "selection",
    "num_inducing",
    "bfr_val",
    "bfr_exact",
    "selection_seconds",
    "fit_seconds",
    "latency_single_us",
    "latency_batch_10k_ms",
)


def _sr_run(
    cfg: DictConfig,
    data_path: Path,
    run_dir: Path,
    exact_run: Path,
    selection: str,
    num_inducing: int,
    kernel: str | None = None,
) -> dict[str, Any]:
    """One SR predictor on ``num_inducing`` points chosen by ``selection``, with the
    hyperparameters of the exact run in ``exact_run``: its metrics row (spec in ``run_dir``)."""
    run_cfg = _with_overrides(
        cfg,
        {
            "kernel": {"name": kernel or cfg.kernel.name},
            "data": {"path": str(data_path)},
            "model": {
                **OmegaConf.to_container(cfg.sparse.model, resolve=True),
                "num_inducing": int(num_inducing),
                "selection": str(selection),
                "exact_checkpoint": str(exact_run / "model.pt"),
            },
        },
    )
    return train_and_export(run_cfg, run_dir)


def paper_predictor(cfg: DictConfig, data_path: Path, out: Path) -> dict[str, Any]:
    """The predictor class the paper flew on the machine (its Section 4: Linear + RBF, SR on
    the best of 1000 random 200-point subsets, BFR 65.37 %), from the ablation's exact run of
    that kernel, exported to TorchScript: its metrics row and ``predictor`` path."""
    spec = cfg.validation.paper_predictor
    exact_run = out / "ablation" / f"kernel={spec.kernel}"
    if not (exact_run / "model.pt").is_file():
        raise NapasError(
            f"validation.paper_predictor.kernel={spec.kernel}: the kernel ablation has no exact "
            f"run of it; add it to ablation.kernels {list(cfg.ablation.kernels)}"
        )
    run_dir = out / "sparse" / f"paper_{spec.kernel}_{spec.selection}_M{spec.num_inducing}"
    row = _sr_run(
        cfg, data_path, run_dir, exact_run, spec.selection, spec.num_inducing, spec.kernel
    )
    exported = export_all(
        run_dir / "predictor_spec.pt", out / "predictor_paper", formats=["torchscript"]
    )
    return {
        "row": row,
        "predictor": str(exported["torchscript"]),
        "spec": run_dir / "predictor_spec.pt",
    }


def sparse_section(
    report: Report, cfg: DictConfig, data_path: Path, out: Path, exact_run: Path
) -> dict[str, Any]:
    """Paper Section 4's real-time approximation: SR on M points, four ways to choose them."""
    method_sizes = cfg.sparse.get("method_sizes") or {}
    rows = [
        _sr_run(cfg, data_path, out / "sparse" / f"{method}_M{m}", exact_run, method, m)
        for method in cfg.sparse.methods
        for m in method_sizes.get(method, cfg.sparse.sizes)
    ]
    write_tables(rows, ("model",) + SPARSE_COLUMNS, out / "sparse_summary")
    figures.plot_bfr_vs_inducing(rows, out / "fig_sparse_bfr.png")
    chosen = [
        r
        for r in rows
        if r["selection"] == cfg.sparse.deploy.selection
        and r["num_inducing"] == cfg.sparse.deploy.num_inducing
    ]
    deploy = chosen[0] if chosen else max(rows, key=lambda r: r["bfr_val"])
    exact_bfr = deploy["bfr_exact"]
    text = markdown_table(rows, SPARSE_COLUMNS)
    text += (
        f"\nExact GP with the same kernel ({cfg.kernel.name}, N={deploy['n_train']}): BFR {exact_bfr:.2f} %. "
        f"Deployed: SR with M={deploy['num_inducing']} chosen by `{deploy['selection']}`: BFR {deploy['bfr_val']:.2f} % "
        f"({exact_bfr - deploy['bfr_val']:.2f} points below exact; target <= 3; the paper lost "
        f"{PAPER_TABLE1_BFR['linear_rbf'] - PAPER_FLOWN_BFR:.1f} points, "
        f"{PAPER_TABLE1_BFR['linear_rbf']:.2f} -> {PAPER_FLOWN_BFR} %, with the best of 1000 random subsets). `random_best_of` is scored on a selection split "
        "of leftover training-repetition points, never on the validation repetition. Latency: eager torch mean "
        "predictor, median of repeated calls."
    )
    report.section("4. Real-time predictor: Subset of Regressors (paper Section 4)", text)
    report.figure(
        out / "fig_sparse_bfr.png",
        "Held-out BFR against the number of SR points, per selection method",
    )
    return {
        "rows": rows,
        "deploy": deploy,
        "deploy_dir": str(out / "sparse" / f"{deploy['selection']}_M{deploy['num_inducing']}"),
    }


def export_section(report: Report, spec_path: Path, out: Path) -> dict[str, Any]:
    result = export_all(spec_path, out / "predictor")
    lines = [f"- `{Path(p).name}`" for k, p in result.items() if isinstance(p, (str, Path))]
    parity = getattr(result, "parity", {})
    text = (
        "Posterior-mean predictor exported as plain artifacts that load without napas_gpt or gpytorch:\n"
        + "\n".join(lines)
        + "\n\nParity with the in-process reference on 10k random in-domain inputs (max error / max |y|): "
        + ", ".join(
            f"{k} {v:.1e}" if isinstance(v, float) else f"{k} {v}" for k, v in parity.items()
        )
        + " (requirement 1e-10). Each artifact carries kernel, hyperparameters, input order/units, standardisation, "
        "training-domain box, package version and dataset hash; it flags out-of-domain inputs and clamps its output."
    )
    report.section("5. Exported predictors", text)
    return {
        "paths": {k: str(v) for k, v in result.items() if isinstance(v, (str, Path))},
        "parity": parity,
    }


def reproduce(cfg: DictConfig, out_dir: str | Path) -> dict[str, Any]:
    """Every section in order; ``summary.json`` gets each section's result and its wall
    time (``section_seconds``)."""
    out = Path(out_dir)
    t0 = time.perf_counter()
    report = Report(out, title="napas_gpt: GP disturbance feedforward on the NAPAS twin")
    summary: dict[str, Any] = {}
    seconds: dict[str, float] = {}

    def timed(name: str, run: Any) -> Any:
        start = time.perf_counter()
        value = run()
        seconds[name] = time.perf_counter() - start
        return value

    ds = dataset_from_config(cfg)
    data_path = save_dataset(ds, out / "grid.npz")
    seconds["grid"] = time.perf_counter() - t0
    summary["data"] = timed("data", lambda: data_section(report, ds, out))
    summary["ablation"] = timed(
        "ablation", lambda: ablation_section(report, cfg, data_path, out, ds)
    )
    exact_run = out / "ablation" / f"kernel={cfg.kernel.name}"
    sparse = timed("sparse", lambda: sparse_section(report, cfg, data_path, out, exact_run))
    summary["sparse"] = sparse["rows"]
    deployed_spec = Path(sparse["deploy_dir"]) / "predictor_spec.pt"
    exported = timed("export", lambda: export_section(report, deployed_spec, out))
    summary["export"] = exported
    predictor = Path(exported["paths"]["torchscript"])
    paper = timed("paper_predictor", lambda: paper_predictor(cfg, data_path, out))
    summary["paper_predictor"] = paper["row"]
    summary["simulation"] = timed(
        "validation",
        lambda: simulation_section(report, cfg, predictor, out, paper, sparse["deploy"]["bfr_val"]),
    )
    if cfg.validation.get("diagnosis", {}).get("enabled", False):
        specs = {"gp": deployed_spec, "gp_paper": paper["spec"]}
        summary["validation_diagnosis"] = timed(
            "validation_diagnosis",
            lambda: validation_diagnosis(report, cfg, out, summary["simulation"], specs),
        )
    summary["gap"] = timed(
        "gap_demo", lambda: gap_section(report, cfg, predictor, out, deployed_spec)
    )
    summary["total_seconds"] = time.perf_counter() - t0
    summary["section_seconds"] = seconds
    report.section(
        "Run",
        f"Total time {summary['total_seconds']:.0f} s ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items())
        + "). Config: `.hydra/config.yaml` in this directory.",
    )
    report.write()
    atomic_write_json(out / "summary.json", summary)
    return summary
