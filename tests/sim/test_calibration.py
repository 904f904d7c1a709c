"""Tests of the machine preset and its calibration (napas_gpt.sim.calibration)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from napas_gpt.constants import PAPER_VALIDATION
from napas_gpt.errors import NapasError
from napas_gpt.sim.calibration import (
    MACHINE_EFFECTS,
    Basis,
    calibrate,
    calibration_loss,
    calibration_table,
    fit_scales,
    load_preset,
    machine_twin_config,
    superposed_metrics,
)
from napas_gpt.sim.config import TrajectoryConfig
from napas_gpt.sim.experiment import build_trajectory

ROOT = Path(__file__).resolve().parents[2]


def test_machine_twin_config_scales_the_linear_parameters(twin_cfg):
    cfg = machine_twin_config(twin_cfg, {"force_crosstalk": 2.0, "eddy_damping": 0.0})
    xt = cfg.effects.force_crosstalk
    assert xt.enabled and xt.x_to_z == pytest.approx(0.04) and xt.y_to_z == pytest.approx(-0.03)
    assert not cfg.effects.eddy_damping.enabled  # scale 0 switches an effect off
    assert cfg.effects.actuator_delay.enabled and cfg.effects.actuator_delay.delay == 1e-3
    assert not cfg.effects.gain_error.enabled
    # The static effects are napas's own: the grid and the GP stay the same.
    for name in ("magnet_pitch_ripple", "magnet_inconsistency", "tilt_trend", "frame_coupling"):
        assert cfg.effects[name] == twin_cfg.effects[name]
    with pytest.raises(NapasError, match="no 'force_crosstalk'"):
        machine_twin_config(OmegaConf.create({"effects": {}}), {})


def test_loss_is_zero_at_the_paper_and_one_per_band():
    assert calibration_loss(PAPER_VALIDATION) == 0.0
    off = dict(PAPER_VALIDATION, reduction_l2_pct=PAPER_VALIDATION["reduction_l2_pct"] + 10.0)
    assert calibration_loss(off) == pytest.approx(1.0)
    off = dict(PAPER_VALIDATION, l2_none=PAPER_VALIDATION["l2_none"] * 1.3)
    assert calibration_loss(off) == pytest.approx(1.0)
    assert calibration_loss(dict(PAPER_VALIDATION, l2_none=None)) == math.inf
    table = calibration_table(off)
    assert table.count("| yes |") == 6  # +30 % is on the band's edge, still within
    assert "| l2_none | 6.4 um | 8.32 um | +-30 % | yes |" in table


def _synthetic_basis() -> Basis:
    """A static error the GP removes and one non-compensable effect of known size."""
    t = np.linspace(0.0, 10.0, 4001)
    cv = (t > 2.0) & (t < 8.0)
    static = 10e-6 * np.sin(2 * np.pi * 0.5 * t) * cv
    effect = 1e-6 * np.sin(2 * np.pi * 3.0 * t)
    e0 = np.stack([static, 0.05 * static])
    delta = np.stack([effect, effect])[None]
    return Basis(["force_crosstalk"], e0, delta, cv)


def test_superposition_and_fit_recover_a_known_scale():
    basis = _synthetic_basis()
    m0 = superposed_metrics(basis, [0.0])
    assert m0["reduction_l2cv_pct"] == pytest.approx(95.0, abs=1e-9)
    m = superposed_metrics(basis, [2.0])
    gp = basis.e0[1] + 2.0 * basis.delta[0, 1]
    assert m["l2_none"] == pytest.approx(
        np.sqrt(np.mean((basis.e0[0] + 2.0 * basis.delta[0, 0]) ** 2))
    )
    assert m["reduction_l2_pct"] == pytest.approx(
        100 * (1 - np.sqrt(np.mean(gp**2)) / m["l2_none"])
    )
    # Only the crosstalk is searched here: fit its scale against the loss directly.
    effects = [e for e in MACHINE_EFFECTS if e.name == "force_crosstalk"]
    scale = fit_scales(basis, effects, grid_points=5)["force_crosstalk"]
    lo, hi = effects[0].bounds
    grid = np.linspace(lo, hi, 201)
    best = grid[np.argmin([calibration_loss(superposed_metrics(basis, [s])) for s in grid])]
    assert lo <= scale <= hi and scale == pytest.approx(best, abs=0.02)
    with pytest.raises(NapasError, match="other effects"):
        fit_scales(basis)


@pytest.fixture(scope="module")
def calibrated(short_cfg, short_predictor, tmp_path_factory):
    out = tmp_path_factory.mktemp("calibration")
    result = calibrate(
        short_cfg, short_predictor, out / "run", out / "napas_machine.yaml", grid_points=3
    )
    return short_cfg, result


def test_calibrate_writes_a_preset_that_flies_as_fitted(calibrated):
    cfg, result = calibrated
    preset = load_preset(result.preset, cfg.twin)
    assert preset == machine_twin_config(cfg.twin, result.scales)
    for effect in MACHINE_EFFECTS:
        assert preset.effects[effect.name].enabled
        if effect.bounds is not None:
            lo, hi = effect.bounds
            assert lo <= result.scales[effect.name] <= hi
    text = result.preset.read_text()
    assert "assumption about a machine we do not have" in text and "plausible:" in text
    # The superposition predicts the flown (re-simulated) validation closely.
    for key in ("l2_none", "linf_none", "l2cv_none"):
        assert result.superposed[key] == pytest.approx(result.achieved[key], rel=1e-3)
    for key in ("reduction_l2_pct", "reduction_l2cv_pct"):
        assert result.superposed[key] == pytest.approx(result.achieved[key], abs=0.1)
    assert result.table.count("\n") == 7 and (result.preset.parent / "run/metrics.json").exists()


def test_calibrate_bad_input(short_cfg, tmp_path):
    with pytest.raises(NapasError, match="is not a file"):
        calibrate(short_cfg, tmp_path / "missing.pt", tmp_path, tmp_path / "p.yaml")
    with pytest.raises(NapasError, match="no 'twin'"):
        calibrate({}, tmp_path / "missing.pt", tmp_path, tmp_path / "p.yaml")
    with pytest.raises(NapasError, match="cannot read"):
        load_preset(tmp_path / "missing.yaml", short_cfg.twin)


def test_presets_compose(twin_cfg):
    """twin=napas_machine over the napas base; trajectory=paper_machine has the paper's duty
    cycle (whole l2 / constant-velocity l2 = 6.4 / 10.2: ~39 % of the time at constant
    velocity) and Fig. 5's gentle acceleration."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(
            config_name="simulate", overrides=["twin=napas_machine", "trajectory=paper_machine"]
        )
    assert cfg.twin.effects.magnet_pitch_ripple == twin_cfg.effects.magnet_pitch_ripple
    for effect in MACHINE_EFFECTS:
        assert cfg.twin.effects[effect.name].enabled
    trajectory = build_trajectory(TrajectoryConfig(**cfg.trajectory), 2000.0)
    assert 0.36 <= trajectory.constant_velocity.mean() <= 0.42
    assert float(np.abs(trajectory.acc).max()) <= 0.0025 + 1e-12


def test_script_bad_input_exits_2(tmp_path, monkeypatch, capsys):
    import runpy

    argv = ["calibrate_twin.py", f"hydra.run.dir={tmp_path}", f"predictor={tmp_path}/no.pt"]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_path(str(ROOT / "scripts" / "calibrate_twin.py"), run_name="__main__")
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: calibrate: predictor=") and err.endswith("(an exported .pt)")
