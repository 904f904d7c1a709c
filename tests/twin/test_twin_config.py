"""Tests of napas_gpt.twin.config and napas_gpt.sim.config: the CLI and the Python API get
the same machine, because every default has one source (the classes' own)."""

from __future__ import annotations

import dataclasses

import pytest
from omegaconf import OmegaConf

from napas_gpt.sim.config import ControlConfig, SimConfig, TrajectoryConfig
from napas_gpt.twin.config import TWIN_EFFECTS, grid_config, twin_config
from napas_gpt.twin.effects import MagnetInconsistency, MagnetPitchRipple
from napas_gpt.twin.plant import Sensors, Twin, build_twin


def _plain(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


@pytest.mark.parametrize("name", ["generate", "simulate", "reproduce"])
def test_cli_twin_is_the_python_twin(name, compose_config):
    cfg = compose_config(name)
    assert _plain(cfg.twin) == _plain(twin_config())
    if "grid" in cfg:
        assert _plain(cfg.grid) == _plain(grid_config())


def test_python_defaults_build_the_config_twin():
    twin = build_twin(twin_config())
    assert list(twin.effects) == list(TWIN_EFFECTS)
    ripple = twin.effects["magnet_pitch_ripple"]
    assert vars(ripple) == vars(MagnetPitchRipple())
    # The inconsistency's modulated ripple follows the pitch ripple (interpolated keys).
    assert twin.effects["magnet_inconsistency"].ripple_amplitude == ripple.amplitude
    assert _plain(OmegaConf.create(dataclasses.asdict(twin.sensors))) == _plain(
        OmegaConf.create(dataclasses.asdict(Sensors()))
    )
    default = Twin(effects={})
    assert (twin.mass, twin.inertia, twin.gravity) == (
        default.mass,
        default.inertia,
        default.gravity,
    )
    assert [e.enabled for e in twin.effects.values()] == [True] * 4 + [False] * 5


def test_interpolated_ripple_follows_an_override(compose_config):
    cfg = compose_config("generate", ["twin.effects.magnet_pitch_ripple.amplitude=2.0"])
    twin = build_twin(cfg.twin)
    assert twin.effects["magnet_inconsistency"].ripple_amplitude == 2.0
    assert MagnetInconsistency().ripple_amplitude == MagnetPitchRipple().amplitude


def test_cli_sim_groups_are_the_dataclass_defaults(compose_config):
    cfg = compose_config("simulate")
    assert _plain(cfg.sim) == dataclasses.asdict(SimConfig())
    assert _plain(cfg.control) == dataclasses.asdict(ControlConfig())
    assert _plain(cfg.trajectory) == dataclasses.asdict(TrajectoryConfig())
    overridden = compose_config("simulate", ["sim.tol=1e-10", "control.bandwidth_hz=20"])
    assert overridden.sim.tol == 1e-10 and overridden.control.bandwidth_hz == 20.0


def test_unknown_or_mistyped_keys_are_refused(compose_config):
    with pytest.raises(Exception, match="no_such_key"):
        compose_config("simulate", ["sim.no_such_key=1"])
    with pytest.raises(Exception, match="tol"):
        compose_config("simulate", ["sim.tol=fast"])
