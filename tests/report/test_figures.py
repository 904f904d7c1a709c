"""napas_gpt.report.figures: every figure is written atomically (the target appears
complete or not at all, no temporary file stays), as a valid PNG, its figure closed; and
each plot shows what its docstring says (panels, shared colour scale, marked peak, noise
ceiling, one line per kernel / selection method)."""

from __future__ import annotations

import matplotlib.image
import matplotlib.pyplot as plt
import numpy as np
import pytest

from napas_gpt.data.spatial import ForceMap, Spectrum
from napas_gpt.report import figures

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def saved(monkeypatch):
    """The figures the plot functions hand to save_figure (still saved for real)."""
    figs = []
    original = figures.save_figure

    def record(fig, path):
        figs.append(fig)
        return original(fig, path)

    monkeypatch.setattr(figures, "save_figure", record)
    return figs


def assert_png(path):
    """A complete PNG: the signature, and matplotlib reads back a non-blank image."""
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert float(image[..., :3].std()) > 0.01  # something is drawn


def assert_alone(path):
    """Only the target is in its directory: the temporary file was renamed or removed."""
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


def force_maps():
    x = np.arange(0.0, 0.02, 0.004)
    y = np.arange(0.0, 0.016, 0.004)
    X, Y = np.meshgrid(x, y)
    first = np.sin(2 * np.pi * X / 0.025) + Y
    second = 3.0 * np.cos(2 * np.pi * Y / 0.025)
    second[1, 2] = np.nan  # a missing grid point
    return [ForceMap(x, y, first), ForceMap(x, y, second)]


def spectrum():
    fx = np.linspace(-200.0, 200.0, 41)
    fy = np.linspace(-200.0, 200.0, 31)
    FX, FY = np.meshgrid(fx, fy)
    amplitude = np.exp(-((FX - 40.0) ** 2 + FY**2) / 200.0)
    return Spectrum(fx, fy, amplitude, dominant_period=0.025, dominant_frequency=(40.0, 0.0))


ABLATION = [
    {"kernel": "rbf", "model": "exact", "bfr_val": 61.5},
    {"kernel": "linear_rbf", "model": "exact", "bfr_val": 74.25},
    {"kernel": "linear_rbf_periodic", "model": "sparse", "bfr_val": 88.0},
]


# ------------------------------------------------------------------ writing
def test_save_figure_writes_a_png_and_closes_the_figure(tmp_path):
    """The returned path is the target, a valid PNG; the figure is closed."""
    open_before = plt.get_fignums()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    out = figures.save_figure(fig, tmp_path / "new" / "line.png")
    assert out == tmp_path / "new" / "line.png"
    assert_png(out)
    assert_alone(out)
    assert plt.get_fignums() == open_before


@pytest.mark.parametrize(
    "name, magic", [("f.pdf", b"%PDF"), ("f.svg", b"<?xml"), ("no_suffix", PNG_SIGNATURE)]
)
def test_the_suffix_picks_the_format(tmp_path, name, magic):
    """The format follows the target's suffix (PNG without one), not the temp file's."""
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    out = figures.save_figure(fig, tmp_path / name)
    assert out.read_bytes()[: len(magic)] == magic
    assert_alone(out)


@pytest.mark.parametrize("existing", [False, True])
def test_a_failed_save_leaves_the_target_as_it_was(tmp_path, existing):
    """A crash mid-write (savefig writes half a file, then fails) leaves the old target
    intact, or no target at all, and no temporary file."""
    target = tmp_path / "fig.png"
    if existing:
        target.write_bytes(b"old figure")
    fig, ax = plt.subplots()

    def half_then_fail(path, **kwargs):
        with open(path, "wb") as f:
            f.write(PNG_SIGNATURE + b"half")
        raise OSError("disk full")

    fig.savefig = half_then_fail
    try:
        with pytest.raises(OSError, match="disk full"):
            figures.save_figure(fig, target)
    finally:
        plt.close(fig)
    if existing:
        assert target.read_bytes() == b"old figure"
        assert_alone(target)
    else:
        assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ the plots
def test_force_maps_share_one_colour_scale(tmp_path, saved):
    """One panel per map, titled by its label, all on the common (NaN-ignoring) colour
    range, in mm; a valid PNG."""
    maps = force_maps()
    out = figures.plot_force_maps(maps, ["rep 0", "rep 1"], tmp_path / "maps.png")
    assert_png(out)
    assert_alone(out)
    (fig,) = saved
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["rep 0", "rep 1"]
    low = min(np.nanmin(m.values) for m in maps)
    high = max(np.nanmax(m.values) for m in maps)
    for ax in panels:
        (mesh,) = ax.collections
        assert mesh.get_clim() == pytest.approx((low, high), rel=1e-12)
        x0, x1 = ax.get_xlim()
        assert x0 <= 0.0 and x1 >= 16.0  # x in mm: 0 .. 16 mm
    assert len(fig.axes) == 3  # two panels and one shared colour bar


def test_spectrum_marks_the_dominant_pitch(tmp_path, saved):
    """The amplitude is shown up to fmax only; the peak is marked at the dominant
    frequency, labelled with its period in mm, with the circle |f| = 1 / period."""
    spec = spectrum()
    out = figures.plot_spectrum(spec, tmp_path / "spec.png", fmax=100.0)
    assert_png(out)
    (fig,) = saved
    ax = fig.axes[0]
    (mesh,) = ax.collections
    shown = (np.abs(spec.fy) <= 100.0).sum() * (np.abs(spec.fx) <= 100.0).sum()
    assert mesh.get_array().size == shown
    peak, circle = ax.lines
    assert (peak.get_xdata()[0], peak.get_ydata()[0]) == (40.0, 0.0)
    assert peak.get_label() == "peak: period 25.00 mm"
    radius = np.hypot(circle.get_xdata(), circle.get_ydata())
    np.testing.assert_allclose(radius, 1.0 / 0.025, rtol=1e-12)


@pytest.mark.parametrize("ceiling", [91.5, None, float("nan")])
def test_ablation_bars_and_the_noise_ceiling(tmp_path, saved, ceiling):
    """One bar per row at its held-out BFR, labelled kernel (model); the y range runs from
    15 points below the worst bar to 100; a dashed ceiling line only if it is finite."""
    out = figures.plot_ablation(ABLATION, tmp_path / "ablation.png", ceiling=ceiling)
    assert_png(out)
    assert_alone(out)
    (fig,) = saved
    ax = fig.axes[0]
    assert [p.get_height() for p in ax.patches] == [61.5, 74.25, 88.0]
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert labels == ["rbf\n(exact)", "linear_rbf\n(exact)", "linear_rbf_periodic\n(sparse)"]
    assert ax.get_ylim() == pytest.approx((61.5 - 15, 100))
    assert [t.get_text() for t in ax.texts] == ["61.50", "74.25", "88.00"]
    if ceiling is not None and np.isfinite(ceiling):
        (line,) = ax.lines
        assert list(line.get_ydata()) == [ceiling, ceiling]
        assert ax.get_legend() is not None
    else:
        assert len(ax.lines) == 0 and ax.get_legend() is None


def test_ablation_y_range_stops_at_zero(tmp_path, saved):
    figures.plot_ablation(
        [{"kernel": "k", "model": "m", "bfr_val": 5.0}], tmp_path / "a.png", ceiling=None
    )
    assert saved[0].axes[0].get_ylim() == pytest.approx((0.0, 100.0))


def test_bfr_against_training_size_one_line_per_kernel(tmp_path, saved):
    """A line per kernel (first-seen order), its points sorted by N, on a log x axis with
    ticks at exactly the measured sizes."""
    rows = [
        {"kernel": "rbf", "n_train": 1000, "bfr_val": 70.0},
        {"kernel": "periodic", "n_train": 250, "bfr_val": 60.0},
        {"kernel": "rbf", "n_train": 250, "bfr_val": 50.0},
        {"kernel": "periodic", "n_train": 1000, "bfr_val": 85.0},
        {"kernel": "rbf", "n_train": 4000, "bfr_val": 75.0},
    ]
    out = figures.plot_bfr_vs_training_size(rows, tmp_path / "size.png")
    assert_png(out)
    (fig,) = saved
    ax = fig.axes[0]
    assert [line.get_label() for line in ax.lines] == ["rbf", "periodic"]
    rbf, periodic = ax.lines
    assert list(rbf.get_xdata()) == [250, 1000, 4000]
    assert list(rbf.get_ydata()) == [50.0, 70.0, 75.0]
    assert list(periodic.get_xdata()) == [250, 1000] and list(periodic.get_ydata()) == [60, 85]
    assert ax.get_xscale() == "log"
    assert list(ax.get_xticks()) == [250, 1000, 4000]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["250", "1000", "4000"]
    assert ax.xaxis.get_minorticklocs().size == 0


@pytest.mark.parametrize("exact", [82.0, None])
def test_bfr_against_inducing_points(tmp_path, saved, exact):
    """A line per selection method (sorted), points sorted by M; with an exact GP in the
    rows, its BFR and the 3-point band below it as horizontal lines."""
    rows = [
        {"selection": "random", "num_inducing": 256, "bfr_val": 70.0},
        {"selection": "greedy", "num_inducing": 64, "bfr_val": 65.0},
        {"selection": "random", "num_inducing": 64, "bfr_val": 55.0},
        {"selection": "greedy", "num_inducing": 256, "bfr_val": 80.0, "bfr_exact": exact},
    ]
    out = figures.plot_bfr_vs_inducing(rows, tmp_path / "sr.png")
    assert_png(out)
    (fig,) = saved
    ax = fig.axes[0]
    greedy, random, *levels = ax.lines
    assert (greedy.get_label(), random.get_label()) == ("greedy", "random")
    assert list(greedy.get_xdata()) == [64, 256] and list(greedy.get_ydata()) == [65.0, 80.0]
    assert list(random.get_xdata()) == [64, 256] and list(random.get_ydata()) == [55.0, 70.0]
    if exact is None:
        assert levels == []
    else:
        assert [line.get_ydata()[0] for line in levels] == [exact, exact - 3.0]
        assert levels[0].get_label() == "exact GP (82.0 %)"
    assert list(ax.get_xticks()) == [64, 256]
