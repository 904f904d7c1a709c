"""The twin's default configuration, built from the classes' own defaults: one source.

Every physical default lives once, in its class (the effects' ``defaults`` or ``__init__``
signature, :class:`~napas_gpt.twin.plant.AirMountDrift`, :class:`~napas_gpt.twin.plant.Sensors`,
:class:`~napas_gpt.twin.grid.GridSpec`) or in :mod:`napas_gpt.constants`. This module reads
them into the ``twin`` and ``grid`` config nodes; :func:`register_configs` stores those in
Hydra's ConfigStore as ``twin/base_napas`` and ``grid/base_paper``, which
``conf/twin/napas.yaml`` and ``conf/grid/paper.yaml`` select. So the Python API
(``MagnetPitchRipple()``, :func:`twin_config`) and the command line
(``twin.effects.tilt_trend.scale=2``) build the same machine.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from napas_gpt.constants import GRAVITY, NAPAS_INERTIAS, NAPAS_MASS
from napas_gpt.effects import Effect
from napas_gpt.twin import effects as static
from napas_gpt.twin import loop_effects as loop
from napas_gpt.twin.grid import GridSpec
from napas_gpt.twin.plant import AirMountDrift, Sensors

__all__ = ["TWIN_EFFECTS", "effect_node", "grid_config", "register_configs", "twin_config"]

#: The twin's effects in config order: static ones on, loop ones off (the quasi-static
#: grid cannot see them; the closed loop can), plus values that follow another effect's.
TWIN_EFFECTS: dict[str, tuple[type[Effect], dict[str, Any]]] = {
    "magnet_pitch_ripple": (static.MagnetPitchRipple, {}),
    "magnet_inconsistency": (
        static.MagnetInconsistency,
        {
            # The modulated ripple is the pitch ripple's fundamental: same pitch and phases.
            "pitch": "${..magnet_pitch_ripple.pitch}",
            "ripple_amplitude": "${..magnet_pitch_ripple.amplitude}",
            "phase_x": "${..magnet_pitch_ripple.phase_x}",
            "phase_y": "${..magnet_pitch_ripple.phase_y}",
        },
    ),
    "tilt_trend": (static.TiltTrend, {}),
    "frame_coupling": (static.FrameCoupling, {}),
    "eddy_damping": (loop.EddyDamping, {"enabled": False}),
    "force_crosstalk": (loop.ForceCrosstalk, {"enabled": False}),
    "actuator_delay": (loop.ActuatorDelay, {"enabled": False}),
    "gain_error": (loop.GainError, {"enabled": False}),
    "sensor_periodic_error": (loop.SensorPeriodicError, {"enabled": False}),
}


def _plain(value: Any) -> Any:
    """Tuples (nested) as lists, the form a config holds."""
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def effect_node(cls: type[Effect], **overrides: Any) -> dict[str, Any]:
    """``{_target_, <every keyword of cls>: its default}``, then ``overrides``."""
    node: dict[str, Any] = {"_target_": f"{cls.__module__}.{cls.__qualname__}"}
    # The effect's own keywords (its table, or its __init__'s), then the switches every
    # effect takes (Effect.__init__).
    node.update({name: _plain(default) for name, default in cls.defaults.items()})
    for init in (cls.__init__, Effect.__init__):
        for name, parameter in inspect.signature(init).parameters.items():
            if parameter.kind is inspect.Parameter.KEYWORD_ONLY:
                node.setdefault(name, _plain(parameter.default))
    node.update(overrides)
    return node


def _twin_node() -> dict[str, Any]:
    return {
        "seed": 0,
        "mass": NAPAS_MASS,
        "inertia": list(NAPAS_INERTIAS),
        "gravity": GRAVITY,
        "effects": {name: effect_node(cls, **extra) for name, (cls, extra) in TWIN_EFFECTS.items()},
        "drift": _plain(dataclasses.asdict(AirMountDrift())),
        "sensors": _plain(dataclasses.asdict(Sensors())),
    }


def twin_config() -> DictConfig:
    """The default twin config (what ``twin: napas`` composes), for the Python API."""
    return OmegaConf.create(_twin_node())


def grid_config() -> DictConfig:
    """The paper's grid (what ``grid: paper`` composes)."""
    return OmegaConf.create(dataclasses.asdict(GridSpec()))


def register_configs(cs: ConfigStore) -> None:
    """Store ``twin/base_napas`` and ``grid/base_paper`` in Hydra's ConfigStore."""
    cs.store(group="twin", name="base_napas", node=_twin_node())
    # GridSpec is frozen (a grid is a value); its config node must take overrides.
    grid = OmegaConf.structured(GridSpec)
    OmegaConf.set_readonly(grid, False)
    cs.store(group="grid", name="base_paper", node=grid)
