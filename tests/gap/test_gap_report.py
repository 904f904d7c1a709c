"""The report: JSON (strict), markdown and figures; parameter formatting."""

from __future__ import annotations

import json

import pytest

from napas_gpt.gap import write_report
from napas_gpt.gap.report import format_parameters

REQUIRED = ("top_effect", "selected", "ranking", "gap_rms_before", "gap_rms_after", "shrink_pct")


def test_report_files(ripple_report, tmp_path):
    write_report(ripple_report, tmp_path)
    for name in (
        "gap_report.json",
        "gap_report.md",
        "gap_time.png",
        "gap_heldout.png",
        "gap_spectrum.png",
        "gap_xy_map.png",
        "gap_ranking.png",
    ):
        assert (tmp_path / name).stat().st_size > 0
    text = (tmp_path / "gap_report.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    for key in REQUIRED:
        assert key in data
    assert set(data["localization"]) >= {"by_axis", "by_phase", "by_band"}
    row = data["ranking"][0]
    assert set(row) >= {"effect", "explained_heldout_pct", "params"}
    md = (tmp_path / "gap_report.md").read_text()
    assert "Top effect: `magnet_pitch_ripple`" in md
    assert "sim: napas_gpt.sim replay" in md


def test_parameters_within_two_errors_are_flagged():
    text = format_parameters({"a": 1.0, "b": 0.1, "c": 2.0}, {"a": 0.1, "b": 0.2})
    assert text.startswith("a = 1 ± 0.1, b = 0.1 ± 0.2 (*not identified*)")
    assert text.endswith("c = 2")
    held = format_parameters({"d": -1.6e-11}, {"d": float("inf")})
    assert held == "d = 0 (held at 0, *not identified*)"


def test_a_finding_without_a_share_is_listed_as_it_reads(ripple_report):
    import copy

    from napas_gpt.gap.report import markdown

    report = copy.deepcopy(ripple_report)
    report.details["generic_findings"] = [
        {"term": "offset", "axis": "z", "text": "constant force on z, -2.71 N", "share_pct": 99.0},
        {
            "term": "payload_weight",
            "axis": "z",
            "text": "it is that weight",
            "explained_by_weight": True,
            "tolerance_n": 0.277,
            "gravity_force_n": 92.2,
        },
    ]
    report.details["confusion_pairs"] = [
        {"a": "gain_error", "b": "static_map_per_log+offset", "correlation": 1.0, "nuisance": True}
    ]
    text = markdown(report)
    assert "- constant force on z, -2.71 N (99 % of the axis' gap)" in text
    assert "cannot tell it from them; the z constant force is the payload's weight" in text
    assert "- it is that weight\n" in text
