r"""Named physical effects: the terms the first-principles model misses.

One :class:`Effect` idea serves the twin and the diagnosis alike: a named physical term with
physical parameters. The twin evaluates it with its true parameters to make "measured"
data; the gap diagnosis fits the same kind of term to a log.

A *static* effect is a z force :math:`F(w)` in newtons that depends only on the GP input
vector :math:`w \in \mathbb{R}^8`, in the paper's order (eq. 8, SI units)::

    w = [x_T^M, y_T^M, x_M^C, y_M^C, z_M^C, chi_M^C, psi_M^C, zeta_M^C]   (m, m, m, m, m, rad, rad, rad)

The first two are the translator position in the metrology frame; the last six are the pose
of the metrology frame relative to the coil array (air-mount motion, um / urad scale).

Writing your own effect
-----------------------
Subclass :class:`StaticEffect`, list its parameters in ``defaults`` (or write a keyword-only
``__init__``, see :class:`~napas_gpt.effects.Effect`), implement :meth:`StaticEffect.force` (a
torch function of ``w`` with shape ``(..., 8)`` returning ``(...)`` newtons, float64,
differentiable) and list it in the twin config with a ``_target_``::

    twin:
      effects:
        my_effect:
          _target_: mylab.effects.CableSlab
          enabled: true
          scale: 1.0
          stiffness: 120.0

or from the command line ``+twin.effects.my_effect._target_=mylab.effects.CableSlab``.
The keyword arguments ``enabled`` and ``scale`` are handled by the base class; ``scale=1``
means the effect's default, realistic magnitude.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from napas_gpt.data.geometry import translator_in_coil_frame
from napas_gpt.effects import StaticEffect, above
from napas_gpt.errors import NapasError


class MagnetPitchRipple(StaticEffect):
    r"""Force ripple periodic in the translator position relative to the coil array.

    .. math::
        F = A_1 [\cos k u + \cos k v] + A_{11} \cos k u \cos k v
            + \sum_h A_h [\cos(h k u + \phi_h) + \cos(h k v + \phi_h)],
        \quad k = 2\pi / p

    with (u, v) from :func:`translator_in_coil_frame`, so a pose drift shifts the ripple.
    The pitch p (m) is the magnet pitch seen by the coils, 2.5-3 cm on NAPAS (paper Fig. 4).
    An optional amplitude field (set by :class:`MagnetInconsistency`) modulates A_1.
    """

    name = "magnet_pitch_ripple"
    defaults = {
        "pitch": 0.027,
        "amplitude": 3.0,
        "cross_amplitude": 1.0,
        "harmonics": ((2, 0.35, 0.6), (3, 0.45, 1.3)),
        "phase_x": 0.4,
        "phase_y": -0.9,
    }
    checks = {
        "pitch": above(0.0, " m", convert=StaticEffect.check),
        # (h, A_h, phi_h) triples.
        "harmonics": lambda value, name, where: [
            (float(h), float(a), float(p)) for h, a, p in value
        ],
    }

    def force(self, w: Tensor) -> Tensor:
        u, v = translator_in_coil_frame(w[..., :2], w[..., 2:])
        k = 2.0 * math.pi / self.pitch
        ku, kv = k * u + self.phase_x, k * v + self.phase_y
        f = self.amplitude * (torch.cos(ku) + torch.cos(kv))
        f = f + self.cross_amplitude * torch.cos(ku) * torch.cos(kv)
        for h, a, ph in self.harmonics:
            f = f + a * (torch.cos(h * ku + ph) + torch.cos(h * kv + ph))
        return f


FIELD_BLOCK_ROWS = 256
"""Rows of the magnet-inconsistency field evaluated per block: its (256, 2, 256) float64
argument (1 MB) stays in the CPU's cache through the block's five passes."""


class MagnetInconsistency(StaticEffect):
    r"""Magnet-to-magnet inconsistency: a smooth random spatial field (seeded).

    Two parts, both random Fourier-feature fields of correlation length ``length`` (m) in
    the coil-frame position (u, v):

    * an additive field a(u, v) of standard deviation ``std`` (N);
    * a relative modulation m(u, v) of the pitch ripple's fundamental (std
      ``modulation_std``), because inconsistent magnets change the ripple amplitude
      locally: :math:`F = a(u,v) + m(u,v)\, A_1 [\cos k u + \cos k v]`.

    The modulated part is what a product RBF x Periodic kernel describes naturally.
    """

    name = "magnet_inconsistency"

    def __init__(
        self,
        *,
        std: float = 0.9,
        length: float = 0.02,
        modulation_std: float = 0.25,
        pitch: float = 0.027,
        ripple_amplitude: float = 3.0,
        phase_x: float = 0.4,
        phase_y: float = -0.9,
        num_features: int = 256,
        seed: int = 7,
        **switches: Any,
    ) -> None:
        super().__init__(**switches)
        if not length > 0:
            raise NapasError(f"effect {self.name}: length must be > 0 m, got {length}")
        n = int(num_features)
        if n < 1 or n != num_features:
            raise NapasError(
                f"effect {self.name}: num_features must be a whole number >= 1, got {num_features}"
            )
        g = torch.Generator().manual_seed(int(seed))
        # Random Fourier features of a squared-exponential field: frequencies ~ N(0, 1/l^2).
        self.register_buffer(
            "freq", torch.randn(2, n, 2, generator=g, dtype=torch.float64) / length
        )
        self.register_buffer(
            "phase", 2 * math.pi * torch.rand(2, n, generator=g, dtype=torch.float64)
        )
        self.std = float(std)
        self.modulation_std = float(modulation_std)
        self.pitch = float(pitch)
        self.ripple_amplitude = float(ripple_amplitude)
        self.phase_x = float(phase_x)
        self.phase_y = float(phase_y)
        self.num_features = n
        # Contiguous u and v frequencies: broadcasting over a strided view of ``freq``
        # costs more than the multiply itself.
        self.register_buffer("freq_u", self.freq[..., 0].contiguous())
        self.register_buffer("freq_v", self.freq[..., 1].contiguous())
        self._scratch_pair: tuple[Tensor, Tensor] | None = None

    def _fields(self, u: Tensor, v: Tensor) -> Tensor:
        """Both random-feature fields (..., 2): ``sqrt(2/n) sum_j cos(f_j . (u, v) + phi_j)``.

        One (rows, 2, n) argument tensor, updated in place: the arithmetic (and so every
        bit of the result) is that of the two fields evaluated one by one, with a third
        of the memory traffic. This field is the costliest part of a closed-loop run.
        Without autograd it runs in blocks of :data:`FIELD_BLOCK_ROWS` rows through two
        scratch tensors of this effect: a block's five passes then stay in the CPU cache
        (a whole chunk's 8 MB do not), and no multi-MB temporaries are allocated (page
        faults cost as much as the arithmetic). Each row's sum is the same either way.
        """
        shape = u.shape
        u, v = u.reshape(-1), v.reshape(-1)
        scale = math.sqrt(2.0 / self.num_features)
        if torch.is_grad_enabled() and (u.requires_grad or v.requires_grad):
            arg = u[:, None, None] * self.freq_u
            arg.add_(v[:, None, None] * self.freq_v)
            arg.add_(self.phase)
            return (scale * arg.cos_().sum(-1)).reshape(shape + (2,))
        fields = u.new_empty((u.shape[0], 2))
        arg_block, tmp_block = self._scratch(u)
        for start in range(0, u.shape[0], FIELD_BLOCK_ROWS):
            uu, vv = u[start : start + FIELD_BLOCK_ROWS], v[start : start + FIELD_BLOCK_ROWS]
            arg, tmp = arg_block[: uu.shape[0]], tmp_block[: uu.shape[0]]
            torch.mul(uu[:, None, None], self.freq_u, out=arg)
            arg.add_(torch.mul(vv[:, None, None], self.freq_v, out=tmp))
            arg.add_(self.phase)
            torch.mul(arg.cos_().sum(-1), scale, out=fields[start : start + uu.shape[0]])
        return fields.reshape(shape + (2,))

    def _scratch(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """Two (FIELD_BLOCK_ROWS, 2, n) scratch tensors for ``like``'s dtype and device."""
        held = self._scratch_pair
        if held is None or held[0].dtype != like.dtype or held[0].device != like.device:
            size = (FIELD_BLOCK_ROWS,) + tuple(self.freq_u.shape)
            held = (like.new_empty(size), like.new_empty(size))
            self._scratch_pair = held
        return held

    def force(self, w: Tensor) -> Tensor:
        u, v = translator_in_coil_frame(w[..., :2], w[..., 2:])
        k = 2.0 * math.pi / self.pitch
        ripple = self.ripple_amplitude * (
            torch.cos(k * u + self.phase_x) + torch.cos(k * v + self.phase_y)
        )
        fields = self._fields(u, v)
        return self.std * fields[..., 0] + self.modulation_std * fields[..., 1] * ripple


class TiltTrend(StaticEffect):
    r"""Linear trend in x, y from the tilt of the coil array (paper: linear kernel term).

    A tilted coil array changes the airgap linearly over the stroke; the levitation force
    changes with the airgap through the magnetic stiffness :math:`k_g` (N/m):

    .. math:: F = k_g [(\psi_0 + \psi) (u - u_0) - (\chi_0 + \chi) (v - v_0)]

    with the static tilts chi_0, psi_0 (rad) plus the measured drifts chi, psi (w[5], w[6]).
    """

    name = "tilt_trend"
    defaults = {"gap_stiffness": 4.0e4, "chi0": -120e-6, "psi0": 180e-6, "center": (0.055, 0.055)}
    checks = {"center": lambda value, name, where: (float(value[0]), float(value[1]))}

    def force(self, w: Tensor) -> Tensor:
        u, v = translator_in_coil_frame(w[..., :2], w[..., 2:])
        chi, psi = w[..., 5], w[..., 6]
        gap = (self.psi0 + psi) * (u - self.center[0]) - (self.chi0 + chi) * (v - self.center[1])
        return self.gap_stiffness * gap


class FrameCoupling(StaticEffect):
    r"""Dependence on the coil/metrology translation: airgap z and in-plane offsets.

    .. math:: F = k_z z_M^C + k_x x_M^C + k_y y_M^C

    (N/m each). The airgap term is the levitation stiffness; the in-plane terms come from
    the commutation being computed for a coil position that is off by the air-mount motion.
    """

    name = "frame_coupling"
    defaults = {"gap_stiffness": 1.0e5, "x_stiffness": 1.5e4, "y_stiffness": -1.0e4}

    def force(self, w: Tensor) -> Tensor:
        return (
            self.gap_stiffness * w[..., 4]
            + self.x_stiffness * w[..., 2]
            + self.y_stiffness * w[..., 3]
        )


__all__ = [
    "FrameCoupling",
    "MagnetInconsistency",
    "MagnetPitchRipple",
    "TiltTrend",
]
