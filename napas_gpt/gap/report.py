"""Gap report: ``gap_report.json``, ``gap_report.md`` and figures, written atomically."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.gap.core import GapReport
from napas_gpt.gap.local_map import LOCAL_MAP_NAME
from napas_gpt.gap.payload import gain_error_reading
from napas_gpt.gap.report_figures import (
    plot_discrepancy,
    plot_gap_time,
    plot_heldout,
    plot_ranking,
    plot_spectrum,
    plot_xy_map,
)
from napas_gpt.gap.shrink import RUNAWAY_GROWTH
from napas_gpt.io import atomic_write_json, atomic_write_text

__all__ = ["format_parameters", "markdown", "verdict_markdown", "write_report"]


def _clean(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats -> None, numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _fmt(x: Any, unit: str = "", scale: float = 1.0) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x * scale:.3g}{unit}"


def format_parameters(params: dict[str, float], std: dict[str, float]) -> str:
    """``name = value ± std`` per parameter, flagging ones within 2 std of zero."""
    out = []
    for k, v in params.items():
        e = std.get(k)
        if e is None:
            out.append(f"{k} = {_fmt(v)}")
        elif not math.isfinite(e):
            # No column was fitted (a term held at 0, or an axis dropped): its value is 0,
            # whatever round-off the restricted solve left.
            out.append(f"{k} = 0 (held at 0, *not identified*)")
        elif abs(v) < 2.0 * e:
            out.append(f"{k} = {_fmt(v)} ± {_fmt(e)} (*not identified*)")
        else:
            out.append(f"{k} = {_fmt(v)} ± {_fmt(e)}")
    return ", ".join(out)


def _ci(ci: Any) -> str:
    if not ci or any(v is None or not math.isfinite(v) for v in ci):
        return ""
    return f" [{ci[0]:.1f}, {ci[1]:.1f}]"


def _section(title: str, columns: Sequence[str] = (), align: str = "") -> list[str]:
    """The lines that open a markdown section ``title`` (with its ``#`` marks), then the
    head of a table of ``columns`` if any, aligned by ``align`` (a letter a column: ``l``
    left, ``r`` right, ``c`` centred)."""
    lines = ["", title, ""]
    if columns:
        marks = {"l": "---", "r": "---:", "c": ":-:"}
        lines += ["| " + " | ".join(columns) + " |", "|" + "".join(marks[a] + "|" for a in align)]
    return lines


def _pooling_note(d: dict[str, Any]) -> str:
    """Which axis the pooled shares are mostly about (they weight each axis by its gap
    energy, so one large axis hides what the others show; the per-axis table has them)."""
    shares = {a: v.get("gap_share_pct", 0.0) for a, v in d.get("per_axis", {}).items()}
    if len(shares) < 2:
        return ""
    top = max(shares, key=lambda a: shares[a])
    return (
        f". Both are pooled over the axes, weighted by their gap energy: {top} carries "
        f"{shares[top]:.0f} % of it here (per axis: the table below)"
    )


def _map_note(d: dict[str, Any]) -> str:
    """The per-log map's pooled share, which the re-simulation cannot add (it is refitted
    on each log and does not transfer), so the shrink is below what the explained share
    implies."""
    share = sum(
        v.get("shares_pct", {}).get(LOCAL_MAP_NAME, 0.0) * v.get("gap_share_pct", 0.0) / 100.0
        for v in d.get("per_axis", {}).values()
    )
    if share < 0.5:
        return ""
    return (
        f"; {share:.0f} points of the explained share are the learned map's error fitted on "
        "each log in-sample (`static_map_per_log`), which the re-simulation does not add, so "
        "the shrink is below what the explained share implies"
    )


def _md_summary(report: GapReport, d: dict[str, Any]) -> list[str]:
    """Title, top effect, selection and shrink, with how the headline figures relate."""
    boot = d.get("bootstrap", {})
    explained = d.get("explained_heldout_pct", 0.0)
    lines: list[str] = [
        f"**Top effect: `{report.top_effect}`** - {d['decision']}.",
        "",
        f"- named effects (named on some axis): "
        f"{', '.join(f'`{s}`' for s in report.selected) or 'none'}",
        f"- the named effects alone explain **{d.get('effects_explained_pct', 0.0):.1f} %** of "
        f"the test part's gap above the noise floor; with the generic terms "
        f"**{explained:.1f} %**{_ci(boot.get('explained_ci'))}{_pooling_note(d)}",
        f"- re-simulated with every accepted term the test gap shrinks by "
        f"**{report.shrink_text}**{_ci(boot.get('shrink_ci'))} (rms of the gap above the "
        "floor: a share E of the gap *energy* explained is a shrink of 100 (1 - sqrt(1 - E)), "
        f"so 54 % explained is 32 % shrink; shrinks above "
        f"{d['shrink'].get('resolution_pct', 0.0):.1f} % are within the noise)"
        f"{_map_note(d)}",
        "- every figure here is on the *test* part, which played no role in choosing the "
        "effects; [a, b] are 90 % block-bootstrap intervals",
        f"- axes with a gap above the noise floor: {', '.join(d['gap_present_axes']) or 'none'}",
    ]
    for name, axes in (d["shrink"].get("dropped_unstable") or {}).items():
        lines.append(
            f"- `{name}` is not named on {', '.join(axes)}: with its fitted values there the "
            "sim's closed loop diverges (no stable machine has them; they fit a response of "
            "the loop, not a force)"
        )
    for name, axes in (d["shrink"].get("dropped_runaway") or {}).items():
        lines.append(
            f"- `{name}` is not named on {', '.join(axes)}: re-simulated with its fitted values "
            f"the gap there grows to more than {RUNAWAY_GROWTH:g} times the gap without it (the "
            "machine flew this log: the fit follows the loop's own response, not a force); the "
            "attribution ran again without it there"
        )
    if d.get("alternatives"):
        lines.append(
            f"- also nearly as consistent with the held-out data (alone) as `{report.selected[0]}`: "
            + ", ".join(
                f"`{a['effect']}` ({a['explained_heldout_pct']:.0f} % of the gap on "
                f"{a['axis']}, against {a['first_explained_pct']:.0f} %)"
                if "axis" in a
                else f"`{a['effect']}` ({a['explained_heldout_pct']:.0f} %)"
                for a in d["alternatives"]
            )
            + " -- these data separate them weakly"
        )
    if d.get("partial_effects"):
        lines.append(
            "- accepted by the selection but named on no axis (not asserted): "
            + ", ".join(f"`{p}`" for p in d["partial_effects"])
        )
    bounded = [r for r in report.ranking if r.get("on_bound")]
    if bounded:
        items = []
        for r in bounded:
            values = ", ".join(f"{k} = {r['params'].get(k, math.nan):.4g}" for k in r["on_bound"])
            items.append(f"`{r['effect']}` ({values})")
        lines.append(
            "- **not identified** (a nonlinear parameter ended on its search bound; never "
            "reported as a finding): " + ", ".join(items)
        )
    return lines


def _md_verdicts(report: GapReport, d: dict[str, Any]) -> list[str]:
    """Per-axis verdicts, generic findings, confusion and selection frequency."""
    columns = ["axis", "verdict", "named effects", "generic terms", "explained % [90 % CI]", "note"]
    lines = _section("## Per-axis verdicts (test part)", columns, "llllll")
    for axis, v in d.get("per_axis", {}).items():
        note = v.get("note", "")
        limit = v.get("detection_limit")
        if not note and limit is not None:
            note = f"library detection limit {limit:.2g}"
        lines.append(
            f"| {axis} | {v['verdict']} | {', '.join(v['effects']) or '-'} | "
            f"{', '.join(v['generic']) or '-'} | {v['explained_pct']:.1f}{_ci(v.get('explained_ci'))}"
            f" | {note} |"
        )
    lines.append(
        "\nRule: an effect is named on an axis where it explains, significantly, at least "
        f"{100 * d['significance']['min_axis_share']:.0f} % of what the earlier terms "
        "left there, and the axis is `effect` when all terms explain at least "
        f"{100 * d['significance']['min_explained']:.0f} % of its gap; a gap that only the "
        "generic terms explain stays `unexplained` (module `napas_gpt.gap.verdict`). "
        "The loop effects are also searched beyond the learned map's error refitted on each "
        "log (`static_map_per_log`, module `napas_gpt.gap.local_map`): that term's share is "
        "in-sample, it names no effect."
    )
    findings = d.get("generic_findings", [])
    lines += _section("### Generic findings (not library effects)")
    lines += [
        f"- {f['text']}"
        + (f" ({f['share_pct']:.0f} % of the axis' gap)" if "share_pct" in f else "")
        for f in findings
    ] or ["- none"]
    boot = d.get("bootstrap", {})
    freq = {k: v for k, v in boot.get("selection_frequency", {}).items() if v > 0}
    if freq:
        lines += _section(f"### Selection frequency over {boot.get('n_resamples', 0)} resamples")
        lines += [
            f"- `{k}`: {100 * v:.0f} %" for k, v in sorted(freq.items(), key=lambda kv: -kv[1])
        ]
        lines.append(
            "\n(moving-block resamples of the training and ranking parts, each selected again "
            "with the step and axis rules and the sign constraints; the nuisance block, the "
            "two-way rule and the search beyond the per-log map are not rerun, so an effect "
            "named only beyond the map shows a lower frequency than its evidence.)"
        )
    pairs = d.get("confusion_pairs", [])
    weight = next((f for f in findings if f.get("term") == "payload_weight"), None)
    lines += _section("### Confounded pairs (whitened signature correlation > 0.9)")
    lines += [
        f"- `{p['a']}` ~ `{p['b']}`: {p['correlation']:+.3f}"
        + (
            " (not searched beyond them: these logs cannot tell it from them"
            + (f"; {gain_error_reading(weight)})" if weight and p["a"] == "gain_error" else ")")
            if p.get("nuisance")
            else ""
        )
        for p in pairs
    ] or ["- none"]
    return lines


def _md_limits(report: GapReport, d: dict[str, Any]) -> list[str]:
    """Detection limits and the discrepancy model."""
    limits = d.get("detection_limits", {})
    title = "## Detection limits (rms of the smallest detectable term, test part)"
    lines = _section(title, ["candidate", *AXIS_NAMES], "l" + "r" * 6)
    for name, per_axis in limits.items():
        cells = []
        for axis in AXIS_NAMES:
            e = per_axis.get(axis)
            if e is None:
                cells.append("")
            elif not e["observable"]:
                cells.append("unobservable")
            elif "confounded_with" in e:
                cells.append("confounded")
            else:
                cells.append(f"{e['force_rms_limit']:.2g}")
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    lines.append(
        "\n(N on x, y, z and N m on rx, ry, rz: a term of this rms has a 50 % chance to pass "
        "the selection's threshold; *unobservable*: the loop and whitening leave no signature; "
        "*confounded*: the per-log map and offset absorb it here, at any size.)"
    )
    disc = d.get("discrepancy", {})
    lines += _section("## Discrepancy model of what stays unexplained")
    if not disc.get("fits"):
        lines.append("- no unexplained axis")
    for axis, fit in disc.get("fits", {}).items():
        top = sorted(fit["relevance"].items(), key=lambda kv: -kv[1])[:3]
        if fit["explained_pct"] < 10.0:
            lines.append(
                f"- {axis}: the GP over the motion signals explains {fit['explained_pct']:.1f} % "
                "of the remaining force on the test part: nothing it can localise"
            )
        else:
            lines.append(
                f"- {axis}: explains {fit['explained_pct']:.1f} % of the remaining force on the test "
                "part; depends most on " + ", ".join(f"{k} ({100 * v:.0f} %)" for k, v in top)
            )
    return lines


def _md_ranking(report: GapReport, d: dict[str, Any]) -> list[str]:
    """Ranking table and the fitted parameters of the selected effects."""
    columns = ["effect", "kind", "held-out explained %", "total %", "train %", "z", "significant"]
    lines = _section(
        "## Ranking (each candidate alone, fitted on training data)", columns, "llrrrrc"
    )
    for r in report.ranking:
        lines.append(
            f"| `{r['effect']}` | {r['kind']} | {r['explained_heldout_pct']:.1f} | "
            f"{r['explained_heldout_total_pct']:.1f} | {r['explained_train_pct']:.1f} | "
            f"{_fmt(r['z_score'])} | {'yes' if r['significant'] else 'no'} |"
        )
    if d["selected_params"]:
        lines += _section("## Fitted parameters of the selected effects")
        stds = d.get("selected_params_std", {})
        for name, params in d["selected_params"].items():
            lines.append(f"- `{name}`: {format_parameters(params, stds.get(name, {}))}")
        lines.append(
            "\n(± one standard error from the training fit, the larger of the classical and a "
            "block-robust estimate over 0.5 s blocks; *not identified* where the value is within "
            "two standard errors of zero: these logs barely excite that term, or it is confounded "
            "with a structured residual.)"
        )
    return lines


def _md_before_after(report: GapReport, d: dict[str, Any]) -> list[str]:
    """The held-out gap before / after, per axis."""
    columns = [
        "axis",
        "error rms before",
        "after",
        "force rms before [N]",
        "after [N]",
        "shrink of the excess %",
    ]
    lines = _section("## Gap before / after (held-out)", columns, "lrrrrr")
    for a, row in d["shrink"]["per_axis"].items():
        unit = " um" if a in ("x", "y", "z") else " urad"
        lines.append(
            f"| {a} | {_fmt(row['error_rms_before'], unit, 1e6)} | {_fmt(row['error_rms_after'], unit, 1e6)} | "
            f"{_fmt(row['force_rms_before'])} | {_fmt(row['force_rms_after'])} | {row['excess_shrink_pct']:.1f} |"
        )
    return lines


def _md_where(report: GapReport, d: dict[str, Any]) -> list[str]:
    """Where the gap lies on the real log: axis, phase, band, regressors."""
    loc = report.localization
    columns = ["axis", "error rms", "force rms [N]", "excess over noise", "gap"]
    lines = ["", "## Where the gap lies (real log)", *_section("### By axis", columns, "lrrrc")]
    for a, row in loc["by_axis"].items():
        unit = " um" if a in ("x", "y", "z") else " urad"
        lines.append(
            f"| {a} | {_fmt(row['error_rms'], unit, 1e6)} | {_fmt(row['force_rms'])} | "
            f"{_fmt(row['excess_over_noise'])} | {'yes' if row['gap_present'] else 'no'} |"
        )
    columns = ["phase", "share", "x", "y", "z"]
    lines += _section("### By phase (display-band force rms [N])", columns, "lrrrr")
    for name, row in loc["by_phase"].items():
        fr = row["force_rms"]
        lines.append(
            f"| {name} | {100 * row['fraction']:.0f} % | {_fmt(fr['x'])} | {_fmt(fr['y'])} | {_fmt(fr['z'])} |"
        )
    bands = list(next(iter(loc["by_band"].values())).keys())
    title = "### By band (share of the excess over the noise floor)"
    lines += _section(title, ["axis", *bands], "l" + "r" * len(bands))
    for a in ("x", "y", "z"):
        row = loc["by_band"][a]
        lines.append(
            f"| {a} | "
            + " | ".join(f"{100 * row[b]['excess_fraction']:.0f} %" for b in bands)
            + " |"
        )
    coh = loc["coherence"]
    lines += _section("### Strongest regressors (correlation with the display-band gap)")
    lines.append(
        f"- pitch estimated from the z gap: {_fmt(coh['pitch_estimate_m'], ' mm', 1e3)} "
        f"(R^2 {_fmt(coh['pitch_r2_z'])})"
    )
    for a, row in coh["axes"].items():
        lines.append(
            f"- {a}: "
            + ", ".join(f"{k} (r = {row['correlation'][k]:+.2f})" for k in row["strongest"])
        )
    return lines


def _md_data_and_rule(report: GapReport, d: dict[str, Any]) -> list[str]:
    """The data, the sim, the significance rule, figures and timing."""
    data = d["data"]
    lines = _section("## Data")
    for key in ("real", "heldout"):
        info = data.get(key)
        if not info:
            continue
        lines.append(
            f"- {key}: `{info['source']}`, {info['samples']} samples at {info['sample_rate']:g} Hz, "
            f"{len(info['nan_segments'])} NaN segment(s) ({info['nan_samples']} samples) excluded, "
            f"{100 * info['excluded_fraction']:.2f} % of samples excluded"
        )
    lines.append(f"- held-out: {data['split']}")
    sim = d["sim"]
    lines.append(
        f"- sim: {sim['engine']}, static model {sim['static_model']}, "
        f"controller {sim['controller']['bandwidth_hz']} Hz at {sim['controller']['fs']:g} Hz"
    )
    for note in sim["notes"]:
        lines.append(f"- note: {note}")
    sig = d["significance"]
    lines += [
        "",
        "## Significance rule",
        "",
        f"{sig['rule']} (z_critical {sig['z_critical']}, min_step_fraction "
        f"{sig['min_step_fraction']}, min_explained {sig['min_explained']}). The noise floor "
        "is estimated from the data: the PSD model white cos^2 + sensor (2 sin)^4 fitted in "
        f"{sig['noise_band_hz'][0]:.0f}-{sig['noise_band_hz'][1]:.0f} Hz to the training residual of "
        "the whole library.",
        "",
        "## Figures",
        "",
        "![gap against time](gap_time.png)",
        "![held-out before/after](gap_heldout.png)",
        "![spectrum](gap_spectrum.png)",
        "![x-y map](gap_xy_map.png)",
        "![ranking](gap_ranking.png)",
        "",
        f"Timing: {', '.join(f'{k} {v:.1f} s' for k, v in d['timing_s'].items())}.",
    ]
    return lines


def verdict_markdown(report: GapReport) -> str:
    """The per-axis verdicts, generic findings, intervals, confusion, detection limits and
    discrepancy model as markdown (what the main job's report shows)."""
    d = report.to_dict()
    return "\n".join(_md_verdicts(report, d) + _md_limits(report, d)) + "\n"


def markdown(report: GapReport) -> str:
    """The readable report."""
    d = report.to_dict()
    lines = ["# Sim-to-real gap diagnosis", ""]
    parts = (
        _md_summary,
        _md_verdicts,
        _md_ranking,
        _md_before_after,
        _md_limits,
        _md_where,
        _md_data_and_rule,
    )
    for part in parts:
        lines += part(report, d)
    return "\n".join(lines) + "\n"


def write_report(report: GapReport, out_dir: str | Path) -> dict[str, Path]:
    """Write ``gap_report.json``, ``gap_report.md`` and the figures into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": atomic_write_json(out / "gap_report.json", _clean(report.to_dict())),
        "md": atomic_write_text(out / "gap_report.md", markdown(report)),
    }
    if report.arrays:
        paths["gap_time"] = plot_gap_time(report, out / "gap_time.png")
        paths["gap_heldout"] = plot_heldout(report, out / "gap_heldout.png")
        paths["spectrum"] = plot_spectrum(report, out / "gap_spectrum.png")
        paths["xy_map"] = plot_xy_map(report, out / "gap_xy_map.png")
        paths["ranking"] = plot_ranking(report, out / "gap_ranking.png")
    if report.details.get("discrepancy", {}).get("fits"):
        paths["discrepancy"] = plot_discrepancy(report, out / "gap_discrepancy.png")
    return paths
