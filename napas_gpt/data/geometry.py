r"""Frame geometry of the GP input ``w`` (paper eq. 8), shared by the twin and the gap.

``w = [x_T^M, y_T^M, x_M^C, y_M^C, z_M^C, chi_M^C, psi_M^C, zeta_M^C]``: the translator in
the metrology frame, then the metrology frame's pose relative to the coil array.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

__all__ = ["translator_in_coil_frame"]

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def translator_in_coil_frame(xy: Array, q_cm: Array) -> tuple[Array, Array]:
    r"""In-plane translator position relative to the coil array, small-angle kinematics [m].

    .. math:: p_T^C = p_M^C + R(\zeta)\, p_T^M \approx (x + x_c - \zeta y,\; y + y_c + \zeta x)

    ``xy`` (..., 2) is the translator in the metrology frame, ``q_cm`` (..., 6) the
    coil/metrology pose ``w[2:8]``. This is why a drift of the air-mounted metrology
    frame shifts every coil-fixed effect. numpy or torch.
    """
    x, y = xy[..., 0], xy[..., 1]
    return x + q_cm[..., 0] - q_cm[..., 5] * y, y + q_cm[..., 1] + q_cm[..., 5] * x
