"""napas_gpt.twin.plant: the twin built from its config group (overrides, a user's own
effect by ``_target_``, a bad target as a one-line error)."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from napas_gpt.effects import StaticEffect
from napas_gpt.errors import NapasError
from napas_gpt.twin.plant import build_twin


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


@pytest.mark.parametrize(
    ("override", "expect"),
    [
        ("drift.correlation_time=0", "twin.drift: correlation_time [s] must be positive"),
        ("drift.between_std=[1e-6,0]", "twin.drift: between_std must be a list of 6 numbers"),
        ("sensors.pose_noise=[1,2]", "twin.sensors: pose_noise must be a list of 6 numbers"),
        ("sensors.force_noise=-1", "twin.sensors: force_noise [N] must be >= 0"),
        ("sensors.position_noise=nan", "twin.sensors: position_noise [m] must be >= 0"),
    ],
)
def test_a_bad_drift_or_sensor_setting_is_one_line_naming_it(twin_cfg, override, expect):
    cfg = OmegaConf.merge(twin_cfg, OmegaConf.from_dotlist([override]))
    with pytest.raises(NapasError) as err:
        build_twin(cfg)
    assert str(err.value).startswith(expect) and "\n" not in str(err.value)
