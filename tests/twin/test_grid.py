"""napas_gpt.twin.grid: the paper's grid experiment (46 x 46 points, six repetitions), its
calibration against the paper, seeds and per-repetition pose offsets;
the full-stroke grid (``grid=full_stroke``) and the static fields on it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from napas_gpt.data.statistics import repeat_deviation
from napas_gpt.errors import NapasError
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin


def test_paper_grid_has_46_points_per_axis():
    pts = GridSpec().points()
    assert pts.shape == (46 * 46, 2)
    assert pts.min() == pytest.approx(0.01) and pts.max() == pytest.approx(0.1)


def test_a_step_that_does_not_divide_the_span_stays_inside_the_box():
    """0.09 m at 4 mm is 22.5 steps: 23 points per axis up to 0.098 m, none past x_max."""
    pts = GridSpec(step=0.004).points()
    assert pts.shape == (23 * 23, 2) and pts.max() == pytest.approx(0.098)


@pytest.mark.parametrize(
    ("spec", "expect"),
    [
        (GridSpec(step=0.5), "grid.step 0.5 m is larger than the x span"),
        (GridSpec(step=1e-9), "points: is the step in m?"),
        (GridSpec(dwell=-1.0), "grid.dwell must be >= 0 s"),
    ],
)
def test_a_grid_that_cannot_be_run_is_one_line(spec, expect):
    with pytest.raises(NapasError, match=expect) as err:
        spec.points()
    assert "\n" not in str(err.value)


def test_calibration_matches_paper(twin):
    """Full paper grid: repeat deviation ~0.46 N (0.5 % of m g), disturbance std ~3 N."""
    ds = grid_experiment(twin, GridSpec(), seed=0)
    assert len(ds) == 6 * 2116
    mads = [repeat_deviation(ds, 0, k) for k in range(1, 6)]
    assert 0.35 < np.mean(mads) < 0.6
    assert 2.3 < ds.y.std() < 4.0
    assert np.mean(ds.fz_ff) == pytest.approx(9.4 * 9.81)
    # BFR ceiling 1 - sigma_e/sigma_y must leave room for the paper's 85.77 %
    assert 1 - twin.sensors.force_noise / ds.y.std() > 0.86


def test_grid_is_reproducible(twin, small_grid):
    a = grid_experiment(twin, small_grid, seed=3)
    b = grid_experiment(twin, small_grid, seed=3)
    c = grid_experiment(twin, small_grid, seed=4)
    assert np.array_equal(a.fz, b.fz) and np.array_equal(a.w, b.w)
    assert not np.array_equal(a.fz, c.fz)


def test_repetitions_have_own_pose_offsets(small_dataset):
    means = [
        small_dataset.w[small_dataset.experiment == e, 4].mean() for e in small_dataset.experiments
    ]
    assert np.std(means) > 0.5e-6  # um-scale air-mount offsets between repetitions
    assert np.abs(small_dataset.w[:, 2:]).max() < 1e-4


def test_full_stroke_grid_has_the_issue_s_size(compose_config):
    cfg = compose_config("generate", ["grid=full_stroke"])
    spec = GridSpec(**cfg.grid)
    xy = spec.points()
    assert len(xy) == 101 * 101
    assert len(xy) * spec.repetitions == 61206
    assert (spec.x_max - spec.x_min, spec.y_max - spec.y_min) == pytest.approx((0.2, 0.2))
    assert np.allclose(np.diff(np.unique(xy[:, 0])), 0.002)
    # Only the stroke differs from the paper grid: same pitch, repetitions, dwell.
    assert (spec.step, spec.repetitions, spec.dwell) == (0.002, 6, 1.5)


def test_paper_grid_is_unchanged_beside_the_full_stroke(compose_config):
    spec = GridSpec(**compose_config("generate").grid)
    assert spec == GridSpec()
    xy = spec.points()
    assert len(xy) == 46 * 46 and spec.repetitions == 6
    assert xy[0].tolist() == [0.01, 0.01] and xy[-1].tolist() == pytest.approx([0.01, 0.1])


def test_static_fields_are_sensible_over_the_full_stroke():
    """Each static effect is finite over 0.01..0.21 m and keeps the size it has on the
    paper's stroke (the stationary fields), or grows linearly with the distance from the
    centre (the tilt trend), not beyond what the tilt explains."""
    twin = build_twin(twin_config())
    g = torch.linspace(0.01, 0.21, 41, dtype=torch.float64)
    x, y = torch.meshgrid(g, g, indexing="ij")
    w = torch.zeros(x.numel(), 8, dtype=torch.float64)
    w[:, 0], w[:, 1] = x.reshape(-1), y.reshape(-1)
    inside = (w[:, 0] <= 0.1) & (w[:, 1] <= 0.1)
    for name, effect in twin.static_effects.items():
        f = effect.force(w)
        assert bool(torch.isfinite(f).all()), name
        if name == "tilt_trend":
            k, (cx, cy) = effect.gap_stiffness, effect.center
            bound = k * (abs(effect.psi0) * (0.21 - cx) + abs(effect.chi0) * (0.21 - cy))
            assert float(f.abs().max()) <= bound * (1 + 1e-12)
        elif float(f[inside].std()) > 0:
            ratio = float(f[~inside].std() / f[inside].std())
            assert 0.7 < ratio < 1.4, (name, ratio)


def test_full_stroke_run_config(compose_config):
    """``scripts/full_stroke.py``'s config: train.yaml on the full-stroke grid, SGPR on
    every training-repetition point."""
    from napas_gpt.gp.config import model_config

    cfg = compose_config("full_stroke")
    assert GridSpec(**cfg.grid) == GridSpec(**compose_config("generate", ["grid=full_stroke"]).grid)
    mc = model_config(cfg)
    assert (mc.name, mc.selection, mc.num_inducing, mc.selection_points) == ("sgpr", "sgpr", 500, 0)
    assert mc.sparse_points >= 61206
    assert cfg.data.n_train == compose_config("train").data.n_train


def test_a_negative_seed_is_one_line(twin):
    with pytest.raises(NapasError, match=r"^grid experiment: seed must be a whole number >= 0"):
        grid_experiment(twin, GridSpec(step=0.03, repetitions=1), seed=-1)
