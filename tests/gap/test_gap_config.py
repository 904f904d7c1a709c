"""The structured gap config: one source of defaults, Hydra composition, one-line errors."""

from __future__ import annotations

import pytest
from gap_helpers import ROOT
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from napas_gpt.config import register_all
from napas_gpt.errors import NapasError
from napas_gpt.gap.config import GapConfig, gap_config, merged_config


def _compose(overrides=()):
    register_all()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="diagnose", overrides=list(overrides))


def test_composed_diagnose_config_is_the_dataclass_defaults():
    cfg = _compose(["real=x.npz"])
    composed = OmegaConf.to_container(cfg.gap, resolve=True)
    assert composed == OmegaConf.to_container(OmegaConf.structured(GapConfig), resolve=True)
    assert merged_config(cfg.gap) == merged_config(None)


def test_cli_override_reaches_the_diagnosis_config():
    cfg = _compose(["real=x.npz", "gap.localize.space_bin=0.004", "gap.sim.fs=null"])
    merged = gap_config(cfg.gap)
    assert merged.localize.space_bin == 0.004 and merged.sim.fs is None
    assert merged.localize.settling_time == GapConfig().localize.settling_time


def test_unknown_cli_key_is_refused():
    with pytest.raises(Exception, match="backend"):
        _compose(["real=x.npz", "gap.sim.backend=linear"])


@pytest.mark.parametrize(
    "config, match",
    [
        ({"simm": {}}, r"unknown key 'simm'"),
        ({"sim": {"controller": {"gain": 2.0}}}, r"unknown key 'sim.controller.gain'"),
        ({"localize": {"space_bin": "wide"}}, r"bad value for 'localize.space_bin'"),
    ],
)
def test_bad_config_is_a_one_line_error(config, match):
    with pytest.raises(NapasError, match=match) as err:
        merged_config(config)
    assert "\n" not in str(err.value)


def test_candidates_are_replaced_as_a_whole_other_sections_merge():
    cfg = gap_config({"candidates": {"gain_error": {}}, "sim": {"gravity": 9.8}})
    assert cfg.candidates == {"gain_error": {}}
    assert cfg.sim.gravity == 9.8 and cfg.sim.fs == GapConfig().sim.fs
