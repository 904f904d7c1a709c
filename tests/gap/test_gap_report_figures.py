"""The gap report's figures: each plot function writes a non-empty PNG."""

from __future__ import annotations

import pytest

from napas_gpt.gap import report_figures


@pytest.mark.parametrize(
    "plot", ["plot_gap_time", "plot_heldout", "plot_spectrum", "plot_xy_map", "plot_ranking"]
)
def test_each_figure_is_written(ripple_report, tmp_path, plot):
    path = getattr(report_figures, plot)(ripple_report, tmp_path / f"{plot}.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 1000
