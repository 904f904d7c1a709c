"""napas_gpt.report.markdown: the report builder keeps its sections in order, links figures
relative to the report, and writes the file atomically."""

from __future__ import annotations

from pathlib import Path

import pytest

from napas_gpt.report.markdown import Report


def test_sections_text_and_figures_in_order(tmp_path):
    """The title heads the file; sections, texts and figures follow in the order added,
    stripped and separated by blank lines; a figure links relative to out_dir."""
    figure = tmp_path / "figs" / "fig_ablation.png"
    figure.parent.mkdir()
    figure.write_bytes(b"png")
    report = Report(tmp_path, title="Kernel study")
    report.section("Data", "\n  23 x 23 grid, 3 repetitions.  \n")
    report.text("  Free text.\n")
    report.figure(figure, "Held-out BFR per kernel")
    report.section("Empty")
    out = report.write()
    assert out == tmp_path / "report.md"
    assert out.read_text() == (
        "# Kernel study\n\n"
        "## Data\n\n23 x 23 grid, 3 repetitions.\n"
        "\n"
        "Free text.\n"
        "\n"
        "![Held-out BFR per kernel](figs/fig_ablation.png)\n\n*Held-out BFR per kernel*\n"
        "\n"
        "## Empty\n\n\n"
    )


def test_the_default_title_and_an_empty_report(tmp_path):
    assert Report(tmp_path).write("empty.md").read_text() == "# napas_gpt report\n\n"


def test_a_figure_given_by_a_relative_path(tmp_path, monkeypatch):
    """A figure path relative to the working directory still links relative to out_dir."""
    monkeypatch.chdir(tmp_path)
    out_dir = tmp_path / "run"
    (out_dir / "plots").mkdir(parents=True)
    report = Report(out_dir)
    report.figure("run/plots/a.png", "A")
    assert "![A](plots/a.png)" in report.parts[0]


def test_write_is_atomic_and_replaces_an_old_report(tmp_path):
    """The file is created with its directory, replaces an old one whole, and leaves no
    temporary file next to it."""
    out_dir = tmp_path / "new" / "dir"
    report = Report(out_dir, title="first")
    first = report.write("r.md")
    assert first.read_text() == "# first\n\n"
    report.title = "second"
    report.text("body")
    second = report.write("r.md")
    assert second == first and second.read_text() == "# second\n\nbody\n"
    assert [p.name for p in out_dir.iterdir()] == ["r.md"]


def test_a_failed_write_keeps_the_old_report(tmp_path, monkeypatch):
    """If writing fails midway, the previous report is untouched and no temp file stays."""
    target = Report(tmp_path, title="old").write()
    real_write_text = Path.write_text

    def half_then_fail(self, text, *args, **kwargs):
        real_write_text(self, text[:3], *args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_text", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        Report(tmp_path, title="new").write()
    monkeypatch.undo()
    assert target.read_text() == "# old\n\n"
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"]
