import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from napas_gpt.data.statistics import repeat_deviation
from napas_gpt.effects import StaticEffect
from napas_gpt.errors import NapasError
from napas_gpt.twin.effects import FrameCoupling, MagnetPitchRipple, TiltTrend
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin


def test_paper_grid_has_46_points_per_axis():
    pts = GridSpec().points()
    assert pts.shape == (46 * 46, 2)
    assert pts.min() == pytest.approx(0.01) and pts.max() == pytest.approx(0.1)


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


def test_ripple_shifts_with_coil_pose():
    eff = MagnetPitchRipple(pitch=0.027, harmonics=[])
    w = torch.zeros(1, 8, dtype=torch.float64)
    w[0, 0] = 0.02
    shifted = w.clone()
    shifted[0, 2] = 0.001  # coil/metrology x offset of 1 mm moves the ripple by 1 mm
    moved = w.clone()
    moved[0, 0] += 0.001
    assert torch.allclose(eff(shifted), eff(moved))
    assert not torch.allclose(eff(shifted), eff(w))


def test_ripple_period_is_the_pitch():
    eff = MagnetPitchRipple(pitch=0.025)
    w = torch.zeros(2, 8, dtype=torch.float64)
    w[:, 0] = torch.tensor([0.031, 0.031 + 0.025], dtype=torch.float64)
    w[:, 1] = 0.04
    f = eff(w)
    assert f[0] == pytest.approx(float(f[1]), abs=1e-12)


def test_effect_switches_and_scale():
    w = torch.rand(5, 8, dtype=torch.float64) * 1e-5
    w[:, :2] = torch.rand(5, 2, dtype=torch.float64) * 0.1
    eff = TiltTrend()
    assert torch.allclose(TiltTrend(scale=2.0)(w), 2 * eff(w))
    assert torch.all(TiltTrend(enabled=False)(w) == 0)
    assert torch.allclose(
        FrameCoupling(gap_stiffness=1.0, x_stiffness=0, y_stiffness=0)(w), w[:, 4]
    )


def test_config_overrides_enable_and_scale(twin_cfg):
    cfg = OmegaConf.merge(
        twin_cfg,
        OmegaConf.from_dotlist(
            ["effects.tilt_trend.enabled=false", "effects.frame_coupling.scale=3.0"]
        ),
    )
    twin = build_twin(cfg)
    assert twin.effects["tilt_trend"].enabled is False
    assert twin.effects["frame_coupling"].scale == 3.0
    # interpolation: the inconsistency shares the ripple pitch
    assert twin.effects["magnet_inconsistency"].pitch == twin.effects["magnet_pitch_ripple"].pitch


class ConstantForce(StaticEffect):
    name = "constant_force"

    def __init__(self, *, force_n: float = 1.0, **kw):
        super().__init__(**kw)
        self.force_n = force_n

    def force(self, w):
        return torch.full(w.shape[:-1], self.force_n, dtype=w.dtype)


def test_user_effect_through_config_target(twin_cfg):
    cfg = OmegaConf.merge(
        twin_cfg,
        {
            "effects": {
                "my_effect": {
                    "_target_": f"{__name__}.ConstantForce",
                    "enabled": True,
                    "scale": 1.0,
                    "force_n": 2.5,
                }
            }
        },
    )
    twin = build_twin(cfg)
    base = build_twin(twin_cfg)
    w = torch.zeros(3, 8, dtype=torch.float64)
    w[:, :2] = 0.05
    assert torch.allclose(
        twin.static_disturbance(w) - base.static_disturbance(w),
        torch.full((3,), 2.5, dtype=torch.float64),
    )


def test_bad_effect_target_is_one_line_error(twin_cfg):
    cfg = OmegaConf.merge(twin_cfg, {"effects": {"oops": {"_target_": "no.such.module.Effect"}}})
    with pytest.raises(NapasError, match="twin.effects.oops"):
        build_twin(cfg)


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
