"""Main job section 6: the closed-loop validation on the paper's machine, and its diagnosis.

The validation flies the exported predictors on the machine preset ``validation.twin``
(``twin=napas_machine``: the grid's twin with the loop effects on) along the paper's duty
cycle, beside paper Tables 2-3: the deployed GP and the predictor class the paper flew.
Then the gap diagnosis reads that run's own feedforward-on log (the paper's class, whose
reduction is the paper's) and a second trajectory flown on the same machine, and answers
"why about 47 % and not 93 %": which effects, on which axis, how much of the z error left
each explains. What it names as compensable goes into an exported compensation next to
the GP: the named loop effects' terms and, where it reports the learned static map's own
error, a table of that error along this path (:mod:`napas_gpt.gap.map_correction`) learned
from a second flight of the path with its own noise and air-mount motion. The validation is
then flown again with the compensation, on its own noise, which the table has not seen (GP
alone | GP + compensation | oracle). The preset's loop effects (ground truth) are set beside
what the diagnosis says of each.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from napas_gpt.constants import AXIS_NAMES, PAPER_FLOWN_BFR
from napas_gpt.data.log import ClosedLoopLog, load_log, save_log
from napas_gpt.export.compensation import (
    CompensationSpec,
    CompensationTable,
    reference_compensation,
)
from napas_gpt.export.pipeline import export_all
from napas_gpt.export.spec import load_spec
from napas_gpt.gap import diagnose, write_report
from napas_gpt.gap.compensation import (
    compensation_from_report,
    log_reference_signals,
    report_masses,
)
from napas_gpt.gap.map_correction import fit_map_correction
from napas_gpt.gap.report import GapReport, verdict_markdown
from napas_gpt.io import atomic_write_json
from napas_gpt.report.markdown import Report
from napas_gpt.sim.calibration import paper_comparison_table
from napas_gpt.sim.config import TrajectoryConfig
from napas_gpt.sim.experiment import (
    config_section,
    reduction_pct,
    run_validation,
    validation_table,
)
from napas_gpt.sim.flights import fly_compensated, simulate_logs, true_loop_forces

__all__ = ["machine_config", "simulation_section", "validation_diagnosis"]


def machine_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` with its ``twin`` replaced by the machine preset ``cfg.validation.twin``."""
    vcfg = cfg.copy()
    OmegaConf.set_struct(vcfg, False)
    vcfg.twin = cfg.validation.twin
    return vcfg


def _hydra_choice(group: str) -> str | None:
    """The config Hydra chose for ``group`` (e.g. the twin preset), None outside a Hydra run."""
    if not HydraConfig.initialized():
        return None
    return HydraConfig.get().runtime.choices.get(group)


def _um(value: float | None) -> str:
    return "-" if value is None else f"{1e6 * value:.3g} um"


def _paper_keys(metrics: dict[str, Any], variant: str) -> dict[str, Any]:
    """The :data:`~napas_gpt.constants.PAPER_VALIDATION` metrics of one flown variant."""
    suffix = "" if variant == "gp" else f"_{variant}"
    out = {k: metrics[k] for k in ("l2_none", "linf_none", "l2cv_none")}
    for k in ("l2", "linf", "l2cv"):
        out[f"reduction_{k}_pct"] = metrics[f"reduction_{k}{suffix}_pct"]
    return out


def simulation_section(
    report: Report,
    cfg: DictConfig,
    predictor: Path,
    out: Path,
    paper: dict[str, Any],
    deployed_bfr: float,
) -> dict[str, Any]:
    """Paper Tables 2-3 on the machine preset (``validation.twin``, the loop effects on): the
    deployed GP and the predictor class the paper flew, in one batch with shared noise."""
    metrics = run_validation(
        machine_config(cfg),
        out / "sim",
        predictor,
        extra_predictors={"gp_paper": paper["predictor"]},
        twin_name=_hydra_choice("twin@validation.twin"),
        verbose=False,
    )
    row = paper["row"]
    twin = metrics.get("twin") or "validation.twin"
    text = validation_table(metrics)
    text += (
        f"\n\nThe machine: `twin={twin}` (the grid's twin with the loop effects on: "
        f"{', '.join(metrics['enabled_loop_effects'])}; the split between them is an assumption "
        f"about a machine we do not have), on `trajectory={_hydra_choice('trajectory') or '-'}` "
        f"({metrics['duration_s']:.0f} s). Paper | twin, with the deployed GP and with the "
        f"predictor class the paper flew (its Section 4: {row['kernel']}, SR on the best of "
        f"random {row['num_inducing']}-point subsets, BFR {row['bfr_val']:.2f} % here, "
        f"{PAPER_FLOWN_BFR} % on the machine):\n\n"
        + paper_comparison_table(
            {
                f"twin, deployed GP (BFR {deployed_bfr:.1f} %)": _paper_keys(metrics, "gp"),
                f"twin, paper's class (BFR {row['bfr_val']:.1f} %)": _paper_keys(
                    metrics, "gp_paper"
                ),
            }
        )
        + f"\n\nThe deployed GP removes {metrics['reduction_l2_pct']:.1f} % of the z error "
        f"l2/sqrt(N) ({metrics['gp_share_of_oracle_pct']:.0f} % of the oracle's "
        f"{metrics['oracle_reduction_l2_pct']:.1f} %), the paper's predictor class "
        f"{metrics['reduction_l2_gp_paper_pct']:.1f} % (paper 47 %). The oracle knows the true "
        "static disturbance but not the loop effects, so the "
        f"{_um(metrics['l2_oracle'])} it leaves bound what the loop effects add along this "
        f"trajectory; the paper's class leaves {_um(metrics['l2_gp_paper'])}, the deployed GP "
        f"{_um(metrics['l2_gp'])}. Section 6b diagnoses the paper's class's run."
    )
    ood = metrics.get("gp_out_of_domain_fraction")
    if ood is not None:
        text += (
            f" The predictors flagged at most {100 * ood:.1f} % of the samples out of their "
            "training domain (this run has its own air-mount offset)."
        )
    report.section("6. Closed-loop validation (paper Section 4, Tables 2-3)", text)
    report.figure(
        out / "sim" / "fig_validation.png",
        "Fig. 5 analogue: reference and z error with and without the GP feedforward",
    )
    return metrics


def _logs_line(
    variant: str,
    flown: ClosedLoopLog,
    real: ClosedLoopLog,
    heldout: ClosedLoopLog,
    heldout_vmax: float,
    predictor: Path,
    loop_effects: list[str],
) -> str:
    """The report line on what the diagnosis read: the validation's own run of ``variant``
    (``real``: all of ``flown`` or its window), the held-out flight at ``heldout_vmax``
    [m/s], the sim's learned static model and the machine's loop effects."""
    return (
        f"- real log: this validation's own `{variant}` run (`sim/log_{variant}.npz`, "
        + (
            f"{real.t[-1] - real.t[0]:.0f} s"
            if real is flown
            else f"its {real.t[0]:.0f}..{real.t[-1]:.0f} s: `validation.diagnosis.window_s`"
        )
        + "); held-out: another path on the same machine and GP "
        f"(`sim/gap/log_heldout.npz`, {heldout.t[-1]:.0f} s at "
        f"{1e3 * heldout_vmax:.1f} mm/s); sim: the nominal rigid body and controller "
        f"with `{predictor.name}` as its learned static model. The machine's loop effects: "
        f"{', '.join(loop_effects)}."
    )


def validation_diagnosis(
    report: Report, cfg: DictConfig, out: Path, validation: dict[str, Any], specs: dict[str, Path]
) -> dict[str, Any]:
    """Section 6b: the gap diagnosis of the validation's own feedforward-on log (variant
    ``validation.diagnosis.variant``) against a second trajectory on the same machine, with
    the same predictor as the sim's learned static model; then its compensable effects
    exported beside that GP (its spec in ``specs``, by variant) and the validation flown
    again."""
    dcfg = cfg.validation.diagnosis
    variant = str(dcfg.variant)
    predictor = Path(validation["extra_predictors"].get(variant) or validation["predictor"])
    vcfg = machine_config(cfg)
    gap_out = out / "sim" / "gap"
    flown = load_log(out / "sim" / f"log_{variant}.npz")
    window = dcfg.get("window_s")
    real = flown if window is None else flown.window(*(float(t) for t in window))
    heldout_traj = config_section(dcfg, "heldout", TrajectoryConfig, "validation.diagnosis.heldout")
    heldout = simulate_logs(vcfg, {"heldout": heldout_traj}, predictor, seed=int(dcfg.seed))[
        "heldout"
    ]
    save_log(heldout, gap_out / "log_heldout.npz")
    gap_cfg = OmegaConf.merge(cfg.gap, {"sim": {"predictor": str(predictor)}})
    result = diagnose(real, heldout, gap_cfg)
    write_report(result, gap_out)
    loop_effects = validation["enabled_loop_effects"]
    lines = [
        _logs_line(variant, flown, real, heldout, heldout_traj.vmax, predictor, loop_effects),
        f"- diagnosis: top effect `{result.top_effect}`, selected "
        f"`{'+'.join(result.selected) or 'none'}`, held-out gap shrink {result.shrink_text}",
    ]
    lines += [f"- generic finding: {f['text']}" for f in result.details.get("generic_findings", [])]
    lines.append(_preset_table(true_loop_forces(vcfg, log_reference_signals(real)), result))
    closed = _compensate(
        cfg, vcfg, validation, result, (flown, heldout), predictor, specs[variant], gap_out
    )
    lines += closed.pop("lines")
    text = (
        "\n".join(lines)
        + "\n"
        + verdict_markdown(result)
        + "\n\nFull diagnosis: [sim/gap/gap_report.md](sim/gap/gap_report.md)."
    )
    report.section("6b. Why the paper's class removes about half: the validation diagnosed", text)
    return {
        "variant": variant,
        "top_effect": result.top_effect,
        "selected": list(result.selected),
        "shrink_pct": result.shrink_pct,
        "per_axis": {a: v["verdict"] for a, v in result.details.get("per_axis", {}).items()},
        "generic_findings": [f["text"] for f in result.details.get("generic_findings", [])],
        "timing_s": result.details.get("timing_s", {}).get("total_s"),
        "compensation": closed,
    }


def _ranked_but_small(effect: str, ranking: list[dict[str, Any]]) -> str:
    """For an effect the diagnosis did not name: whether the ranking found it significant
    anyway (with its fitted amplitude, for a periodic sensor error), and how small a share
    of the held-out gap it explains on its axes: too small to be named beside the rest."""
    row = next((r for r in ranking if r.get("effect") == effect), None)
    if row is None or not row.get("significant"):
        return ""
    shares = {a: v for a, v in row.get("per_axis_explained_pct", {}).items() if v > 1e-9}
    if not shares:
        return ""
    amplitudes = {k: v for k, v in row.get("params", {}).items() if k.startswith("amplitude_")}
    fitted = ""
    if amplitudes:
        name = max(amplitudes, key=lambda k: abs(amplitudes[k]))
        fitted = f", fitted {name} = {amplitudes[name]:.3g} m"
    on = ", ".join(f"{v:.2g} % of the held-out gap on {a}" for a, v in shares.items())
    return (
        f"; significant in the ranking (z = {row['z_score']:.0f}{fitted}) but it explains "
        f"only {on}, too little to be named beside the rest"
    )


def _preset_table(truth: dict[str, dict[str, Any]], result: GapReport) -> str:
    """The machine preset's loop effects (ground truth along the diagnosed run) beside
    what the diagnosis says of each: named, below its detection limit, or not told apart."""
    per_axis = result.details.get("per_axis", {})
    limits = result.details.get("detection_limits", {})
    pairs = result.details.get("confusion_pairs", [])
    rows = []
    for effect, true in truth.items():
        named = [a for a, v in per_axis.items() if effect in v.get("effects", [])]
        if "measurement_amplitude" in true:
            size = (
                f"a measurement error of {true['measurement_amplitude']:.2g} m (no force; its "
                "limit is the force m D2 s)"
            )
            verdict = f"named on {', '.join(named)}" if named else "not named"
            if not named and true.get("above_nyquist_share", 0.0) >= 0.5:
                verdict += (
                    f"; at the path's speed it runs at {true['error_frequency_hz']:.2g} Hz, "
                    f"above the {true['nyquist_hz']:.0f} Hz Nyquist frequency for "
                    f"{100 * true['above_nyquist_share']:.0f} % of the moving time: sampled, "
                    "it aliases to a wideband error"
                )
        else:
            size = ", ".join(f"{a} {v:.2g}" for a, v in true["force_rms"].items())
            below = [
                a
                for a, v in true["force_rms"].items()
                if v < limits.get(effect, {}).get(a, {}).get("force_rms_limit", 0.0)
            ]
            verdict = (
                f"named on {', '.join(named)}"
                if named
                else "not named: below its detection limit on " + ", ".join(below)
                if below
                else "not named, though above its detection limit (see the ranking)"
            )
        if not named:
            verdict += _ranked_but_small(effect, result.ranking)
        confused = [
            p["b"] if p["a"] == effect else p["a"] for p in pairs if effect in (p["a"], p["b"])
        ]
        if confused:
            verdict += "; not told apart from " + ", ".join(f"`{c}`" for c in confused)
        lim = ", ".join(
            f"{a} {v['force_rms_limit']:.2g}"
            for a, v in limits.get(effect, {}).items()
            if a in true.get("force_rms", {}) or "measurement_amplitude" in true
        )
        rows.append(f"| `{effect}` | {size} | {lim or '-'} | {verdict} |")
    return (
        "\nThe preset's loop effects (the twin's ground truth, which the diagnosis never "
        "reads) beside the diagnosis:\n\n| effect | true force rms along the run [N, N m] "
        "| detection limit [N, N m] | diagnosis |\n|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )


def _flown_before(validation: dict[str, Any], sim_dir: Path, variant: str) -> dict[str, Any]:
    """``none`` and ``gp`` of :func:`~napas_gpt.sim.flights.fly_compensated` from the
    validation run of ``variant`` (its metrics, and the x / y error of its logs)."""
    out: dict[str, Any] = {}
    for v, flown in (("none", "none"), ("gp", variant)):
        for k in ("l2", "linf", "l2cv"):
            out[f"{k}_{v}"] = validation[f"{k}_{flown}"]
        error = load_log(sim_dir / f"log_{flown}.npz").error
        out[f"l2_x_{v}"] = float(np.sqrt(np.mean(error[:, 0] ** 2)))
        out[f"l2_y_{v}"] = float(np.sqrt(np.mean(error[:, 1] ** 2)))
    return out


def _comp_keys(flown: dict[str, Any]) -> dict[str, Any]:
    """The compensated flight under the validation ``metrics.json`` keys: ``<norm>_comp``
    and ``reduction_<norm>_comp_pct`` for the GP plus the compensation, and
    ``<norm>_oracle_every_effect`` / ``reduction_l2_oracle_every_effect_pct`` for the oracle
    that also compensates every true loop effect (the validation's own ``oracle_*`` knows
    the static disturbance only) [m, %]."""
    out: dict[str, Any] = {}
    for k in ("l2", "linf", "l2cv"):
        out[f"{k}_comp"] = flown[f"{k}_comp"]
        out[f"reduction_{k}_comp_pct"] = reduction_pct(flown[f"{k}_none"], flown[f"{k}_comp"])
        out[f"{k}_oracle_every_effect"] = flown[f"{k}_oracle"]
    out["reduction_l2_oracle_every_effect_pct"] = flown["reduction_l2_oracle_pct"]
    return out


def _map_correction(
    mcfg: Any, result: GapReport, learning: Any, gap_out: Path
) -> tuple[list[CompensationTable], dict[str, Any]]:
    """The in-motion map correction (:mod:`napas_gpt.gap.map_correction`) of each axis on
    which the diagnosis found the learned static map's error, fitted along a learning
    flight of the path (``learning()``: the log, flown only when needed; saved as
    ``log_map_learning.npz``) beside the named effects' terms; ``([], {})`` when off or
    not found."""
    axes = sorted(
        {
            f["axis"]
            for f in result.details.get("generic_findings", [])
            if str(f.get("term", "")).startswith("static_map")
        }
    )
    if mcfg is None or not bool(mcfg.enabled) or not axes:
        return [], {}
    flown = learning()
    save_log(flown, gap_out / "log_map_learning.npz")
    signals = log_reference_signals(flown)
    terms_only = compensation_from_report(result, signals)
    other = reference_compensation(terms_only, signals)[0].numpy()
    masses = report_masses(result)
    tables, fits = [], {}
    for axis in axes:
        table, fit = fit_map_correction(
            flown,
            axis=axis,
            mass=masses[AXIS_NAMES.index(axis)],
            spacing_m=float(mcfg.spacing_m),
            smoothing=float(mcfg.smoothing),
            other=other,
        )
        tables.append(table)
        fits[axis] = {**fit, "spacing_m": float(mcfg.spacing_m), "seed": mcfg.learning_seed}
    return tables, fits


def _table_lines(fits: dict[str, Any], heldout_ood: float | None) -> list[str]:
    return [
        f"- the learned map's error on {axis} is compensated along this path: a "
        f"{1e3 * fit['spacing_m']:g} mm table over the reference x-y ({fit['supported_nodes']}"
        f" of {fit['nodes']} nodes with data), fitted to the force the feedforward missed "
        "along a second flight of the path with its own noise and air-mount motion (seed "
        f"{fit['seed']}, `sim/gap/log_map_learning.npz`: {fit['missed_rms']:.3g} N rms, "
        f"wideband noise included; the table supplies {fit['table_rms']:.3g} N rms along "
        "it). It holds on the path it was learned on only: "
        + (
            f"{100 * heldout_ood:.0f} % of the held-out path lies outside its domain."
            if heldout_ood is not None
            else "elsewhere it is out of its domain."
        )
        for axis, fit in fits.items()
    ]


def _nothing_compensable_line(comp: CompensationSpec) -> str:
    """The report line where the diagnosis names no effect a feedforward compensates."""
    return (
        "- compensation: the diagnosis names no effect a feedforward can compensate"
        + (
            " (not compensable: "
            + ", ".join(f"{n['effect']} ({n['reason']})" for n in comp.not_compensable)
            + ")"
            if comp.not_compensable
            else ""
        )
        + ", so GP + compensation is the GP alone; what is left on z is the flown "
        "predictor's own map error, which only a better map removes (the deployed GP above)."
    )


def _compensated_line(comp: CompensationSpec, flown: dict[str, Any], share: float | None) -> str:
    """The report line of the compensated flight: the z error of none, the GP alone, GP +
    compensation and the oracle [um] with their reductions [%], the share of the oracle's
    reduction that GP + compensation reaches [%], and the in-plane x / y errors [um]."""
    return (
        f"- compensation ({len(comp.terms)} terms, {len(comp.tables)} tables, "
        "`sim/gap/compensated/predictor.pt`; in C `napas_ff_compensation()` in "
        "`sim/gap/compensated/napas_ff.h`), flown again on the validation trajectory with "
        f"its noise and air-mount motion: z error l2/sqrt(N) none {_um(flown['l2_none'])}; "
        f"GP alone {_um(flown['l2_gp'])} ({flown['reduction_l2_gp_pct']:.1f} %); GP + "
        f"compensation {_um(flown['l2_comp'])} ({flown['reduction_l2_comp_pct']:.1f} %); oracle "
        f"(the true map and every true loop effect compensated) {_um(flown['l2_oracle'])} "
        f"({flown['reduction_l2_oracle_pct']:.1f} %). GP + compensation reaches "
        + ("-" if share is None else f"{share:.0f} %")
        + " of the oracle's reduction (target >= 80 %), "
        f"{flown['reduction_l2_comp_pct'] - flown['reduction_l2_gp_pct']:+.1f} points on the "
        "GP alone (target >= +20). In-plane error l2/sqrt(N) x / y: GP alone "
        f"{_um(flown['l2_x_gp'])} / {_um(flown['l2_y_gp'])}, GP + compensation "
        f"{_um(flown['l2_x_comp'])} / {_um(flown['l2_y_comp'])}, oracle "
        f"{_um(flown['l2_x_oracle'])} / {_um(flown['l2_y_oracle'])}."
    )


def _compensate(
    cfg: DictConfig,
    vcfg: DictConfig,
    validation: dict[str, Any],
    result: GapReport,
    logs: tuple[ClosedLoopLog, ClosedLoopLog],
    predictor: Path,
    spec_path: Path,
    gap_out: Path,
) -> dict[str, Any]:
    """The diagnosed compensable effects beside the GP, flown again on the validation
    trajectory (GP alone | GP + compensation | oracle): report lines, and the ``_comp``
    keys added to ``validation`` and its ``metrics.json``.

    ``logs``: the flown run of ``validation.diagnosis.variant`` (whole) and the held-out
    flight. A map-correction table is learned from a second flight of the path with
    ``validation.diagnosis.map_correction.learning_seed`` (its own noise and air-mount
    motion, which the validation's run does not share), so the compensated run is judged
    on noise it has not seen; none and the GP are the validation's own runs (same seed,
    shared noise).
    """
    dcfg = cfg.validation.diagnosis
    flown_log, heldout = logs
    signals = log_reference_signals(flown_log)
    trajectory = config_section(cfg, "trajectory", TrajectoryConfig)
    mcfg = dcfg.get("map_correction")

    def learning() -> ClosedLoopLog:
        seed = int(mcfg.learning_seed)
        return simulate_logs(vcfg, {"learning": trajectory}, predictor, seed=seed)["learning"]

    tables, fits = _map_correction(mcfg, result, learning, gap_out)
    comp = compensation_from_report(result, signals, tables=tables)
    out: dict[str, Any] = {
        "terms": [t.label() for t in comp.terms] + [t.label() for t in comp.tables],
        "not_compensable": comp.not_compensable,
        "map_correction": fits,
    }
    table_lines: list[str] = []
    if fits:
        only_tables = dataclasses.replace(comp, terms=[])
        ood = reference_compensation(only_tables, log_reference_signals(heldout))[1]
        out["heldout_out_of_domain_fraction"] = float(ood.double().mean())
        table_lines = _table_lines(fits, out["heldout_out_of_domain_fraction"])
    if not comp.terms and not comp.tables:
        out["lines"] = [_nothing_compensable_line(comp)]
        atomic_write_json(gap_out / "compensation_metrics.json", out)
        return out
    spec = dataclasses.replace(load_spec(spec_path), compensation=comp)
    # The C header carries the compensation as a second function, for the real-time target.
    exported = export_all(spec, gap_out / "compensated", formats=["torchscript", "c"])
    # The validation flew none and this GP with the same seed and shared noise already.
    flown = fly_compensated(
        vcfg,
        trajectory,
        predictor,
        exported["torchscript"],
        seed=int(cfg.get("seed", 0) or 0),
        variants=("comp", "oracle"),
    )
    flown.update(_flown_before(validation, gap_out.parent, str(dcfg.variant)))
    for v in ("gp", "comp", "oracle"):
        flown[f"reduction_l2_{v}_pct"] = reduction_pct(flown["l2_none"], flown[f"l2_{v}"])
    out.update(flown)
    validation.update(_comp_keys(out))
    atomic_write_json(gap_out.parent / "metrics.json", validation)
    share = (
        100.0 * flown["reduction_l2_comp_pct"] / flown["reduction_l2_oracle_pct"]
        if flown["reduction_l2_oracle_pct"]
        else None
    )
    out["comp_share_of_oracle_pct"] = share
    out["lines"] = table_lines + [_compensated_line(comp, flown, share)]
    atomic_write_json(
        gap_out / "compensation_metrics.json", {k: v for k, v in out.items() if k != "lines"}
    )
    return out
