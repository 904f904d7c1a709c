r"""Static candidates: a z force of the pose ``w``, evaluated along the logged path.

They are *exogenous* (:mod:`napas_gpt.gap.terms`): the basis is a function of the
measured in-plane position and the coil/metrology pose, both taken from the log, so the
fitted term is injected open loop in the re-simulation. The coil-frame position is the
shared geometry :func:`napas_gpt.data.geometry.translator_in_coil_frame`; the candidates
are *fitting bases* (harmonics, linear couplings) and may differ from the twin's
generating model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from napas_gpt.arrays import FloatArray
from napas_gpt.data.geometry import translator_in_coil_frame
from napas_gpt.effects import parse_axis
from napas_gpt.errors import NapasError
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.terms import Basis, Candidate, period_search, place_columns

__all__ = ["FrameCoupling", "MagnetPitchRipple", "TiltTrend"]


class MagnetPitchRipple(Candidate):
    r"""Force ripple periodic in the coil-frame position, pitch estimated from the data.

    .. math::
        F_z = \sum_{h=1}^{H} [a_h \cos hku + b_h \sin hku + c_h \cos hkv + d_h \sin hkv]
              + \sum_{p,r \in \{\cos,\sin\}} e_{pr}\, p(ku)\, r(kv),\qquad k = 2\pi/\lambda

    (u, v) the translator in the coil frame
    (:func:`~napas_gpt.data.geometry.translator_in_coil_frame`). The pitch :math:`\lambda`
    [m] is searched in ``pitch_range`` (NAPAS: 2.5-3 cm seen by the coils) unless ``pitch``
    is fixed.

    Args:
        pitch: fixed pitch [m], or None to estimate it.
        pitch_range: search range [m].
        harmonics: number of harmonics H in u and v.
        cross_terms: include the four products of the fundamentals.
        axis: the axis the ripple acts on (z).
    """

    name = "magnet_pitch_ripple"
    kind = "static"

    def __init__(
        self,
        *,
        pitch: float | None = None,
        pitch_range: Sequence[float] = (0.015, 0.04),
        harmonics: int = 3,
        cross_terms: bool = True,
        axis: str = "z",
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        where = self.where
        self.pitch, self.pitch_range, self.harmonics = period_search(
            pitch, pitch_range, harmonics, where, "pitch"
        )
        self.cross_terms = bool(cross_terms)
        self.axis = parse_axis(axis, where)

    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        return {} if self.pitch is not None else {"pitch": self.pitch_range}

    def nonlinear_grid(self, name: str) -> FloatArray:
        lo, hi = self.pitch_range
        # Log spacing: equal steps in spatial frequency resolution per octave.
        return np.geomspace(lo, hi, 49)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = []
        for h in range(1, self.harmonics + 1):
            names += [f"cos_{h}u", f"sin_{h}u", f"cos_{h}v", f"sin_{h}v"]
        if self.cross_terms:
            names += ["cos_u_cos_v", "cos_u_sin_v", "sin_u_cos_v", "sin_u_sin_v"]
        return names

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        pitch = self.pitch if self.pitch is not None else float(nonlinear["pitch"])
        k = 2.0 * math.pi / pitch
        u, v = translator_in_coil_frame(signals.xy, signals.q_cm)
        cols = []
        for h in range(1, self.harmonics + 1):
            cols += [np.cos(h * k * u), np.sin(h * k * u), np.cos(h * k * v), np.sin(h * k * v)]
        if self.cross_terms:
            cu, su, cv, sv = np.cos(k * u), np.sin(k * u), np.cos(k * v), np.sin(k * v)
            cols += [cu * cv, cu * sv, su * cv, su * sv]
        columns = place_columns(signals.q, [(self.axis, c) for c in cols])
        return Basis(columns, self.basis_names(nonlinear))

    def parameters(self, theta: Sequence[float], nonlinear: Mapping[str, float]) -> dict:
        params = super().parameters(theta, nonlinear)
        if self.pitch is not None:
            params["pitch"] = self.pitch
        th = np.asarray(theta, dtype=np.float64)
        for h in range(self.harmonics):
            a, b, c, d = th[4 * h : 4 * h + 4]
            params[f"amplitude_{h + 1}_u"] = float(math.hypot(a, b))
            params[f"amplitude_{h + 1}_v"] = float(math.hypot(c, d))
        return params


class FrameCoupling(Candidate):
    r"""z force from the coil/metrology translation: airgap and in-plane offsets.

    .. math:: F_z = k_z z_M^C + k_x x_M^C + k_y y_M^C \quad [\mathrm{N/m}]

    Identifiable only where the pose varies within the log; ``smoothing`` [s] averages
    the pose estimate (moving mean) to reduce its measurement noise before the fit.
    """

    name = "frame_coupling"
    kind = "static"

    def __init__(
        self,
        *,
        smoothing: float = 0.0,
        axis: str = "z",
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        self.smoothing = float(smoothing)
        if not (self.smoothing >= 0 and math.isfinite(self.smoothing)):
            raise NapasError(f"{self.where}: smoothing must be >= 0 s, got {smoothing}")
        self.axis = parse_axis(axis, f"{self.where}")

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return ["x_stiffness", "y_stiffness", "gap_stiffness"]

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        pose = signals.q_cm[:, :3]
        n_avg = int(round(self.smoothing * signals.fs))
        if n_avg > 1:
            kernel = np.ones(n_avg) / n_avg
            pad = np.pad(pose, ((n_avg // 2, n_avg - 1 - n_avg // 2), (0, 0)), mode="edge")
            pose = np.stack(
                [np.convolve(pad[:, j], kernel, mode="valid") for j in range(3)], axis=1
            )
        columns = place_columns(signals.q, [(self.axis, pose[:, j]) for j in range(3)])
        return Basis(columns, self.basis_names(nonlinear))


class TiltTrend(Candidate):
    r"""Linear trend in the coil-frame position from a tilted coil array.

    .. math:: F_z = \theta_u (u - u_0) + \theta_v (v - v_0)
                  + k_g [\psi (u - u_0) - \chi (v - v_0)]

    A tilt changes the airgap linearly over the stroke and the levitation force follows
    through the airgap stiffness :math:`k_g`: :math:`\theta_u = k_g \psi_0`,
    :math:`\theta_v = -k_g \chi_0` [N/m] for the static tilts, and the measured tilt drift
    :math:`\chi, \psi` of the coil/metrology pose adds the last term (``drift_terms``).
    :math:`(u_0, v_0)` is the stroke centre (the sim's stage-range centre) [m].
    ``intercept`` adds a free constant (off by default: a constant force is not a tilt,
    and would compete with gain and frame terms for the DC gap).
    """

    name = "tilt_trend"
    kind = "static"

    def __init__(
        self,
        *,
        center: Sequence[float] = (0.055, 0.055),
        drift_terms: bool = True,
        intercept: bool = False,
        axis: str = "z",
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        try:
            self.center = (float(center[0]), float(center[1]))
        except (TypeError, ValueError, IndexError):
            raise NapasError(
                f"{self.where}: center must be [u0, v0] in m, got {center!r}"
            ) from None
        self.drift_terms = bool(drift_terms)
        self.intercept = bool(intercept)
        self.axis = parse_axis(axis, f"{self.where}")

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = ["slope_u", "slope_v"]
        names += ["gap_stiffness"] if self.drift_terms else []
        return names + (["offset"] if self.intercept else [])

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        u, v = translator_in_coil_frame(signals.xy, signals.q_cm)
        du, dv = u - self.center[0], v - self.center[1]
        cols = [du, dv]
        if self.drift_terms:
            cols.append(signals.q_cm[:, 4] * du - signals.q_cm[:, 3] * dv)
        if self.intercept:
            cols.append(np.ones_like(u))
        columns = place_columns(signals.q, [(self.axis, c) for c in cols])
        return Basis(columns, self.basis_names(nonlinear))
