"""napas_gpt.twin.effects: the static fields (ripple, tilt, frame coupling), switches and scale."""

from __future__ import annotations

import pytest
import torch

from napas_gpt.errors import NapasError
from napas_gpt.twin.effects import FrameCoupling, MagnetInconsistency, MagnetPitchRipple, TiltTrend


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


@pytest.mark.parametrize("n", [0, -3, 2.5])
def test_inconsistency_needs_a_whole_number_of_features(n):
    with pytest.raises(NapasError, match="magnet_inconsistency: num_features must be a whole"):
        MagnetInconsistency(num_features=n)
