"""napas_gpt.data.geometry: the translator in the coil frame, against the exact rotation
p_T^C = p_M^C + R(zeta) p_T^M to second order in the small angle, numpy and torch alike."""

from __future__ import annotations

import numpy as np
import torch

from napas_gpt.data.geometry import translator_in_coil_frame


def test_small_angle_kinematics_match_the_exact_rotation():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0.0, 0.1, (50, 2))
    q_cm = np.zeros((50, 6))
    q_cm[:, :2] = rng.normal(0.0, 1e-4, (50, 2))  # 0.1 mm metrology offsets
    q_cm[:, 5] = rng.normal(0.0, 1e-5, 50)  # 10 urad yaw
    x_c, y_c = translator_in_coil_frame(xy, q_cm)
    c, s = np.cos(q_cm[:, 5]), np.sin(q_cm[:, 5])
    exact_x = q_cm[:, 0] + c * xy[:, 0] - s * xy[:, 1]
    exact_y = q_cm[:, 1] + s * xy[:, 0] + c * xy[:, 1]
    # The neglected term is (1 - cos zeta) |p| ~ zeta^2 / 2 * 0.14 m ~ 1e-11 m.
    assert np.max(np.abs(x_c - exact_x)) < 1e-10 and np.max(np.abs(y_c - exact_y)) < 1e-10


def test_numpy_and_torch_agree_and_the_torch_form_has_gradients():
    xy = np.array([[0.02, 0.07]])
    q_cm = np.array([[1e-4, -2e-4, 0.0, 0.0, 0.0, 3e-5]])
    xt = torch.tensor(xy, requires_grad=True)
    out = translator_in_coil_frame(xt, torch.tensor(q_cm))
    assert np.allclose([o.detach().numpy() for o in out], translator_in_coil_frame(xy, q_cm))
    out[0].sum().backward()
    assert torch.allclose(xt.grad, torch.tensor([[1.0, -3e-5]], dtype=torch.float64))
