"""Main job section 7: a sim-to-real gap diagnosis on the twin with a withheld effect.

The "real" machine is the twin with ``gap_demo.withheld`` (loop effects the quasi-static
grid experiments cannot show, e.g. eddy damping) on, flying the exported GP on a training
and a different held-out trajectory; the sim is the nominal loop with the same predictor.
The diagnosis is compared with what was withheld, and its effects are exported as a
compensation beside the GP and flown again (GP alone | GP + compensation | oracle).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from napas_gpt.data.log import save_log
from napas_gpt.export.pipeline import export_all
from napas_gpt.export.spec import load_spec
from napas_gpt.gap import GapReport, diagnose, write_report
from napas_gpt.gap.compensation import compensation_from_report, log_reference_signals
from napas_gpt.gap.report import format_parameters, verdict_markdown
from napas_gpt.io import atomic_write_json
from napas_gpt.report.markdown import Report
from napas_gpt.sim.config import TrajectoryConfig
from napas_gpt.sim.experiment import config_section
from napas_gpt.sim.flights import fly_compensated, simulate_logs

__all__ = ["close_the_loop", "gap_section"]


def close_the_loop(
    cfg: DictConfig,
    result: Any,
    log: Any,
    trajectory: TrajectoryConfig,
    predictor: Path,
    spec_path: Path,
    out: Path,
    withheld: list[str],
    seed: int,
) -> tuple[list[str], dict[str, Any]]:
    """The diagnosed effects as an exported compensation next to the GP, flown again on the
    "real" twin: report lines and the metrics (:func:`~napas_gpt.sim.flights.fly_compensated`)."""
    comp = compensation_from_report(result, log_reference_signals(log))
    spec = dataclasses.replace(load_spec(spec_path), compensation=comp)
    exported = export_all(spec, out / "compensated", formats=["torchscript"])
    metrics = fly_compensated(
        cfg, trajectory, predictor, exported["torchscript"], loop_effects=withheld, seed=seed
    )
    metrics["terms"] = [t.label() for t in comp.terms]
    metrics["not_compensable"] = comp.not_compensable
    atomic_write_json(out / "compensation_metrics.json", metrics)

    def um(v: str) -> str:
        return f"{1e6 * metrics[f'l2_{v}']:.3g} um"

    def red(v: str) -> str:
        return f"{metrics[f'reduction_l2_{v}_pct']:.1f} %"

    lines = [
        f"- closing the loop: the diagnosed effects as an exported compensation "
        f"(`gap/compensated/predictor.pt`: {len(comp.terms)} terms"
        + (
            f"; not compensable by feedforward: "
            f"{', '.join(n['effect'] + ' (' + n['reason'] + ')' for n in comp.not_compensable)}"
            if comp.not_compensable
            else ""
        )
        + '), flown again on the training trajectory of the "real" twin. z error '
        f"l2/sqrt(N): none {um('none')}; GP alone {um('gp')} ({red('gp')}); GP + compensation "
        f"{um('comp')} ({red('comp')}); oracle (the true static map and every true loop effect "
        f"compensated) {um('oracle')} ({red('oracle')}). In-plane error l2/sqrt(N) x / y: "
        f"GP alone {1e6 * metrics['l2_x_gp']:.3g} / {1e6 * metrics['l2_y_gp']:.3g} um, GP + "
        f"compensation {1e6 * metrics['l2_x_comp']:.3g} / {1e6 * metrics['l2_y_comp']:.3g} um",
    ]
    return lines, metrics


def _axis_lines(result: GapReport) -> list[str]:
    """Per axis with a gap: its held-out equivalent force and error before and after, and
    the axes where less than half is explained."""
    per_axis = result.details.get("shrink", {}).get("per_axis", {})
    present = result.details.get("gap_present_axes", [])
    lines: list[str] = []
    for axis in present:
        row = per_axis.get(axis)
        if row is None:
            continue
        unit = "um" if axis in ("x", "y", "z") else "urad"
        lines.append(
            f"- held-out gap on `{axis}`: equivalent force {row['force_rms_before']:.3g} -> "
            f"{row['force_rms_after']:.3g} {'N' if unit == 'um' else 'N m'} rms, error "
            f"{1e6 * row['error_rms_before']:.3g} -> {1e6 * row['error_rms_after']:.3g} {unit} rms"
        )
    left = [
        a for a in present if a in per_axis and per_axis[a].get("excess_shrink_pct", 0.0) < 50.0
    ]
    if left:
        lines.append(
            f"- left on `{', '.join(left)}` (less than half of that axis' gap explained): no library "
            "candidate explains it on held-out data, so the diagnosis names none for it. On the "
            "twin this is mostly the learned static model's own residual along the path (the twin has "
            "nothing else there but the small z part of the withheld effect), which only a better GP "
            "removes."
        )
    return lines


def _parameter_lines(result: GapReport, cfg: DictConfig, withheld: list[str]) -> list[str]:
    """The fitted parameters with their errors, beside the twin's own (which the diagnosis
    never saw)."""
    lines: list[str] = []
    fit = result.details.get("selected_params", {})
    stds = result.details.get("selected_params_std", {})
    for name, params in fit.items():
        lines.append(
            f"- fitted `{name}` (SI units): {format_parameters(params, stds.get(name, {}))}"
        )
    for name in withheld:
        truth = OmegaConf.to_container(cfg.twin.effects[name], resolve=True)
        shown = {k: v for k, v in truth.items() if k not in ("_target_", "enabled")}
        lines.append(f"- twin truth of `{name}` (its own parameterisation): `{shown}`")
    if fit:
        lines.append(
            "- errors: the larger of the classical and a block-robust (0.5 s blocks) "
            "estimate, so a term confounded with a structured residual (on z, the learned "
            "model's own error along the path) gets a wide error, not a false precision"
        )
    return lines


def _judge(result: GapReport, withheld: list[str]) -> tuple[str, bool, list[str]]:
    """The diagnosis against what was withheld: the expected answer (the withheld effects
    joined by ``+``), whether the top effect is right (several withheld: all of them
    selected) and the selected effects that were not withheld."""
    expected = "+".join(withheld) if withheld else "none"
    top_correct = result.top_effect == (withheld[0] if len(withheld) == 1 else expected) or (
        len(withheld) > 1 and set(withheld) <= set(result.selected)
    )
    return expected, top_correct, [e for e in result.selected if e not in withheld]


def _diagnosis_lines(
    result: GapReport,
    logs: dict[str, Any],
    trajectories: dict[str, TrajectoryConfig],
    withheld: list[str],
) -> list[str]:
    """The "real" logs and the sim, what was withheld beside what the diagnosis found, and
    the held-out gap shrink (with its bootstrap interval where there is one)."""
    expected, top_correct, extra = _judge(result, withheld)
    found = "+".join(result.selected) if result.selected else result.top_effect
    ci = result.details.get("bootstrap", {}).get("shrink_ci")
    return [
        f'- "real" logs: the twin with `{", ".join(withheld) or "nothing"}` switched on '
        f"(the grid experiments, being quasi-static, could not show it), flying the exported GP "
        f"feedforward; training trajectory {logs['train'].t[-1]:.1f} s at "
        f"{1e3 * trajectories['train'].vmax:.0f} mm/s, held-out trajectory (another path) "
        f"{logs['heldout'].t[-1]:.1f} s at {1e3 * trajectories['heldout'].vmax:.0f} mm/s",
        "- sim: nominal rigid body and controller, the exported predictor as its learned static model; "
        "the diagnosis reads only the logs and the predictor file",
        f"- withheld: `{expected}`; diagnosis: top effect `{result.top_effect}` "
        f"({'correct' if top_correct else 'NOT the withheld effect'}), selected `{found}`"
        + (
            f"; the extra `{', '.join(extra)}` is a gap of the sim's own learned model (the "
            "GP's residual), which the diagnosis rightly reports: it is there in these logs"
            if top_correct and extra
            else ""
        ),
        f"- held-out gap shrink after adding the accepted terms: {result.shrink_text}"
        + (f" (90 % CI {ci[0]:.1f} - {ci[1]:.1f} %)" if ci else ""),
    ]


def _ranking_table(result: GapReport) -> str:
    """Markdown: each candidate's share of the held-out gap [%] and its significance."""
    return "| candidate | held-out gap explained % | significant |\n|---|---:|:-:|\n" + "\n".join(
        f"| {r['effect']} | {r['explained_heldout_pct']:.1f} | {'yes' if r.get('significant') else 'no'} |"
        for r in result.ranking
    )


GAP_FIGURES = (
    ("gap_time.png", "Gap (real - sim) as an equivalent force against time, phases marked"),
    ("gap_ranking.png", "Candidate effects ranked by the held-out gap they explain"),
    ("gap_discrepancy.png", "Discrepancy GP: the motion signals the unexplained gap depends on"),
)


def gap_section(
    report: Report, cfg: DictConfig, predictor: Path, out: Path, spec_path: Path | None = None
) -> dict[str, Any]:
    """One sim-to-real gap diagnosis: the twin gets an effect the grid data could not show.

    The "real" machine is the twin with ``gap_demo.withheld`` (loop effects, e.g. eddy
    damping: velocity-dependent, so the quasi-static grid experiments never saw it) on,
    flying the exported GP feedforward on a training and a different held-out trajectory.
    The sim is the nominal loop with the same exported predictor as its learned static
    model, so the static part of the gap is only the GP's own residual.
    """
    demo = cfg.gap_demo
    withheld = [str(n) for n in demo.withheld]
    trajectories = {
        name: config_section(
            demo.trajectories, name, TrajectoryConfig, f"gap_demo.trajectories.{name}"
        )
        for name in ("train", "heldout")
    }
    gap_out = out / "gap"
    logs = simulate_logs(cfg, trajectories, predictor, loop_effects=withheld, seed=int(demo.seed))
    for name, log in logs.items():
        save_log(log, gap_out / f"log_{name}.npz")
    gap_cfg = OmegaConf.merge(cfg.gap, {"sim": {"predictor": str(predictor)}})
    result = diagnose(logs["train"], logs["heldout"], gap_cfg)
    write_report(result, gap_out)
    lines = _diagnosis_lines(result, logs, trajectories, withheld) + _axis_lines(result)
    closed: dict[str, Any] = {}
    if spec_path is not None and (result.selected or result.details.get("partial")):
        more, closed = close_the_loop(
            cfg,
            result,
            logs["train"],
            trajectories["train"],
            predictor,
            spec_path,
            gap_out,
            withheld,
            int(demo.seed),
        )
        lines += more
    lines += _parameter_lines(result, cfg, withheld)
    text = (
        "\n".join(lines)
        + "\n\n"
        + _ranking_table(result)
        + "\n"
        + verdict_markdown(result)
        + "\n\nFull diagnosis: [gap/gap_report.md](gap/gap_report.md); logs `gap/log_train.npz`, "
        "`gap/log_heldout.npz` (the closed-loop log format). `python scripts/diagnose.py "
        f"real={(gap_out / 'log_train.npz').resolve()} heldout={(gap_out / 'log_heldout.npz').resolve()} "
        f"sim.predictor={Path(predictor).resolve()}` repeats it."
    )
    report.section("7. Sim-to-real gap diagnosis", text)
    for name, caption in GAP_FIGURES:
        if (gap_out / name).is_file():
            report.figure(gap_out / name, caption)
    expected, top_correct, extra = _judge(result, withheld)
    return {
        "expected": expected,
        "top_effect": result.top_effect,
        "selected": list(result.selected),
        "top_effect_correct": top_correct,
        "extra_selected": extra,
        "shrink_pct": result.shrink_pct,
        "per_axis": {a: v["verdict"] for a, v in result.details.get("per_axis", {}).items()},
        "generic_findings": [f["text"] for f in result.details.get("generic_findings", [])],
        "timing_s": result.details.get("timing_s", {}).get("total_s"),
        "compensation": closed,
    }
