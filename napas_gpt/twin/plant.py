"""The digital twin of the NAPAS stage: plant parameters, air-mount drift, sensors, effects.

The twin stands in for the machine. It makes "measured" data in exactly the file formats a
real stage's logs use (see :mod:`napas_gpt.data`), so every downstream tool runs unchanged
on a user's own data. It knows the truth (effect parameters, true pose); tools never ask.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.signal
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import Tensor

from napas_gpt.constants import GRAVITY, NAPAS_INERTIAS, NAPAS_MASS
from napas_gpt.effects import Effect, StaticEffect
from napas_gpt.errors import (
    NapasError,
    finite_number,
    nonnegative_number,
    positive_number,
    six_numbers,
)


@dataclass
class AirMountDrift:
    """Motion of the metrology frame on its passive air mounts, relative to the coil array.

    Between repetitions the pose sits at a new offset (std ``between_std``); within one it
    wanders as an Ornstein-Uhlenbeck process (std ``within_std``, correlation time
    ``correlation_time`` s). Units: m for x, y, z; rad for chi, psi, zeta.
    """

    between_std: tuple[float, ...] = (5e-6, 5e-6, 2e-6, 5e-6, 5e-6, 10e-6)
    within_std: tuple[float, ...] = (1e-6, 1e-6, 0.7e-6, 1e-6, 1e-6, 2e-6)
    correlation_time: float = 900.0
    nominal: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        where = "twin.drift"
        self.between_std = six_numbers(self.between_std, "between_std", where)
        self.within_std = six_numbers(self.within_std, "within_std", where)
        self.nominal = six_numbers(self.nominal, "nominal", where, finite_number)
        self.correlation_time = positive_number(
            self.correlation_time, "correlation_time [s]", where
        )

    def sample(
        self, t: np.ndarray, rng: np.random.Generator, offset: np.ndarray | None = None
    ) -> np.ndarray:
        r"""Pose trajectory (len(t) x 6) at times ``t`` (s) for one repetition.

        Exact Ornstein-Uhlenbeck discretisation, valid for any sample spacing:
        :math:`x_k = a_k x_{k-1} + \sigma \sqrt{1 - a_k^2}\, \xi_k` with
        :math:`a_k = e^{-(t_k - t_{k-1})/\tau}`, started from the stationary distribution.
        On uniform times it is a first-order filter of white noise (one ``lfilter`` call);
        the random stream is the same either way: offset, start, then one draw per sample.
        """
        t = np.asarray(t, dtype=float)
        between = np.asarray(self.between_std, dtype=float)
        within = np.asarray(self.within_std, dtype=float)
        if offset is None:
            offset = np.asarray(self.nominal, dtype=float) + between * rng.standard_normal(6)
        start = within * rng.standard_normal(6)
        xi = rng.standard_normal((len(t), 6))
        if len(t) == 0:
            return np.empty((0, 6))
        dt = np.diff(t, prepend=t[0])
        # Uniform up to the rounding of t: one spacing, one lfilter. math.exp, since
        # numpy's exp may round the last bit differently from the per-sample form.
        uniform = len(t) < 3 or bool(np.allclose(dt[2:], dt[1], rtol=1e-9, atol=0.0))
        if uniform:
            spacing = [(t[-1] - t[0]) / max(len(t) - 1, 1)]
        else:
            spacing = dt[1:]
        a = np.array([math.exp(-float(d) / self.correlation_time) for d in spacing])
        gain = within * np.sqrt(np.maximum(1.0 - a * a, 0.0))[:, None]
        increments = gain[0] * xi if uniform else np.vstack([start, gain * xi[1:]])
        increments[0] = start  # the first sample is the stationary start
        if uniform:
            state = scipy.signal.lfilter([1.0], [1.0, -a[0]], increments, axis=0)
        else:
            state = increments
            for k in range(1, len(t)):
                state[k] = a[k - 1] * state[k - 1] + increments[k]
        return offset + state


@dataclass
class Sensors:
    """Measurement noise of the twin's sensors (standard deviations, SI units).

    ``pose_noise``: eddy-current estimate of the coil/metrology pose (m, m, m, rad, rad, rad).
    ``force_noise``: the settled z force command averaged at one grid point (N).
    ``position_noise``: interferometer noise on the translator position (m).
    """

    pose_noise: tuple[float, ...] = (0.1e-6, 0.1e-6, 0.1e-6, 0.2e-6, 0.2e-6, 0.2e-6)
    force_noise: float = 0.34
    position_noise: float = 5e-9

    def __post_init__(self) -> None:
        where = "twin.sensors"
        self.pose_noise = six_numbers(self.pose_noise, "pose_noise", where)
        self.force_noise = nonnegative_number(self.force_noise, "force_noise [N]", where)
        self.position_noise = nonnegative_number(self.position_noise, "position_noise [m]", where)


@dataclass
class Twin:
    """The stand-in machine: rigid-body parameters plus a set of named effects.

    Args:
        effects: name -> :class:`Effect` (instantiated). Disabled effects stay listed.
        mass: translator mass (kg). The paper's 0.46 N is ~0.5 % of m g at 9.4 kg.
        inertia: (Jx, Jy, Jz) in kg m^2.
        gravity: m/s^2.
    """

    effects: dict[str, Effect]
    mass: float = NAPAS_MASS
    inertia: tuple[float, float, float] = NAPAS_INERTIAS
    gravity: float = GRAVITY
    drift: AirMountDrift = field(default_factory=AirMountDrift)
    sensors: Sensors = field(default_factory=Sensors)

    def __post_init__(self) -> None:
        if not self.mass > 0:
            raise NapasError(f"twin.mass must be > 0 kg, got {self.mass}")
        for name, eff in self.effects.items():
            if not isinstance(eff, Effect):
                raise NapasError(f"twin.effects.{name} is not an Effect (got {type(eff).__name__})")

    @property
    def static_effects(self) -> dict[str, StaticEffect]:
        return {n: e for n, e in self.effects.items() if isinstance(e, StaticEffect)}

    def static_disturbance(
        self, w: Tensor | np.ndarray, *, only: list[str] | None = None
    ) -> Tensor:
        """True static z disturbance F_z^dist(w) in N, summed over the enabled static effects."""
        w_t = torch.as_tensor(w, dtype=torch.float64)
        total = torch.zeros(w_t.shape[:-1], dtype=torch.float64)
        for name, eff in self.static_effects.items():
            if only is not None and name not in only:
                continue
            total = total + eff(w_t)
        return total

    def ground_truth(self) -> dict[str, Any]:
        """Effect names, switches and parameters (written to twin-made files' ``meta``)."""
        out: dict[str, Any] = {}
        for name, eff in self.effects.items():
            params = {
                k: v
                for k, v in vars(eff).items()
                if not k.startswith("_")
                and k != "training"
                and isinstance(v, (int, float, bool, str, list, tuple))
            }
            out[name] = {
                "class": f"{type(eff).__module__}.{type(eff).__qualname__}",
                "kind": eff.kind,
                **params,
            }
        return out


def build_twin(cfg: Mapping[str, Any]) -> Twin:
    """Instantiate a :class:`Twin` from the ``twin`` config group (see ``conf/twin``)."""
    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.create(dict(cfg))
    effects: dict[str, Effect] = {}
    for name, ecfg in (cfg.get("effects") or {}).items():
        if ecfg is None:
            continue
        if "_target_" not in ecfg:
            raise NapasError(f"twin.effects.{name} has no _target_ (the Effect class to use)")
        try:
            eff = instantiate(ecfg)
        except NapasError:
            raise
        except Exception as err:  # hydra wraps import/type errors in deep chains
            cause = err.__cause__ or err
            raise NapasError(
                f"twin.effects.{name}: cannot instantiate {ecfg._target_}: {cause}"
            ) from None
        if not isinstance(eff, Effect):
            raise NapasError(f"twin.effects.{name}: {ecfg._target_} is not a napas_gpt Effect")
        effects[name] = eff
    drift = (
        AirMountDrift(**OmegaConf.to_container(cfg.drift)) if "drift" in cfg else AirMountDrift()
    )
    sensors = Sensors(**OmegaConf.to_container(cfg.sensors)) if "sensors" in cfg else Sensors()
    return Twin(
        effects=effects,
        mass=float(cfg.get("mass", NAPAS_MASS)),
        inertia=tuple(cfg.get("inertia", NAPAS_INERTIAS)),
        gravity=float(cfg.get("gravity", GRAVITY)),
        drift=drift,
        sensors=sensors,
    )
