"""Tests of the closed-loop validation experiment (napas_gpt.sim.experiment, scripts/simulate.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from napas_gpt.data.log import load_log
from napas_gpt.errors import NapasError
from napas_gpt.sim.config import ControlConfig, TrajectoryConfig
from napas_gpt.sim.experiment import (
    build_controller,
    build_trajectory,
    config_section,
    run_validation,
    validation_table,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cfg(short_cfg):
    return short_cfg


@pytest.fixture(scope="module")
def predictor(short_predictor):
    return short_predictor


@pytest.fixture(scope="module")
def validation(cfg, predictor, tmp_path_factory):
    out = tmp_path_factory.mktemp("validation")
    return out, run_validation(cfg, out, predictor, verbose=False)


def test_metrics_layout_and_reductions(validation):
    out, metrics = validation
    on_disk = json.loads((out / "metrics.json").read_text())
    for key in (
        "l2_none",
        "l2_gp",
        "l2_oracle",
        "linf_none",
        "linf_gp",
        "linf_oracle",
        "l2cv_none",
        "l2cv_gp",
        "l2cv_oracle",
        "linfcv_none",
        "linfcv_gp",
        "linfcv_oracle",
        "reduction_l2_pct",
        "oracle_reduction_l2_pct",
    ):
        assert on_disk[key] == pytest.approx(metrics[key]), key
    assert metrics["variants"] == ["none", "gp", "oracle"]
    # The oracle cancels the static disturbance up to the x-y tracking error: only noise left.
    assert metrics["oracle_reduction_l2_pct"] > 99.0
    assert metrics["l2_oracle"] < 2e-8
    # Even the small untrained test predictor removes a good part of the error.
    assert metrics["reduction_l2_pct"] > 25.0
    assert metrics["l2_gp"] < metrics["l2_none"] and metrics["linf_gp"] < metrics["linf_none"]
    assert metrics["reduction_l2_pct"] == pytest.approx(
        100 * (1 - metrics["l2_gp"] / metrics["l2_none"])
    )
    assert metrics["l2cv_none"] >= metrics["l2_none"] * 0.5
    assert 0.0 <= metrics["gp_out_of_domain_fraction"] <= 1.0
    assert "GP feedforward" in validation_table(metrics)


def test_logs_and_figure(validation):
    out, metrics = validation
    logs = {v: load_log(out / f"log_{v}.npz") for v in ("none", "gp", "oracle")}
    for name, log in logs.items():
        assert len(log) == metrics["n_samples"] and log.sample_rate == 2000.0
        truth = log.meta["twin_ground_truth"]
        assert truth["effects"]["magnet_pitch_ripple"]["pitch"] == 0.027
        assert log.meta["variant"] == name
    # Same noise and air-mount motion in all three runs: only the feedforward differs.
    assert np.array_equal(logs["none"].q_cm, logs["gp"].q_cm)
    assert np.array_equal(logs["none"].f_ff[:, :2], logs["oracle"].f_ff[:, :2])
    z_error = logs["none"].error[:, 2]
    assert np.sqrt(np.mean(z_error**2)) == pytest.approx(metrics["l2_none"], rel=1e-12)
    assert logs["gp"].meta["feedforward"]["type"] == "rigid_body+gp"
    assert (out / "fig_validation.png").stat().st_size > 10_000


def test_without_predictor_runs_none_and_oracle(cfg, tmp_path, capsys):
    metrics = run_validation(cfg, tmp_path, None)
    assert "none and oracle only" in capsys.readouterr().out
    assert metrics["l2_gp"] is None and metrics["reduction_l2_pct"] is None
    assert metrics["gp_skipped_reason"]
    assert not (tmp_path / "log_gp.npz").exists() and (tmp_path / "log_oracle.npz").exists()


def test_paper_trajectory_bounds():
    trajectory = build_trajectory(TrajectoryConfig(), 2000.0)
    assert trajectory.pos.min() == pytest.approx(0.015) and trajectory.pos.max() == pytest.approx(
        0.055
    )
    assert np.abs(trajectory.vel).max() == pytest.approx(0.002, rel=1e-6)
    assert 90.0 < trajectory.duration < 110.0


def test_bad_input(cfg, tmp_path):
    with pytest.raises(NapasError, match="trajectory.vmax"):
        build_trajectory(TrajectoryConfig(vmax=0.0), 2000.0)
    with pytest.raises(NapasError, match="amax"):
        build_trajectory(TrajectoryConfig(amax=-1.0), 2000.0)
    with pytest.raises(NapasError, match="outside the stage range"):
        build_trajectory(TrajectoryConfig(waypoints=[[0.015, 0.015], [0.015, 0.15]]), 2000.0)
    with pytest.raises(NapasError, match="unstable.*phase margin"):
        build_controller(ControlConfig(lowpass_ratio=0.8))
    with pytest.raises(NapasError, match="unknown key"):
        run_validation(OmegaConf.merge(cfg, {"trajectory": {"speed": 1.0}}), tmp_path, None)
    with pytest.raises(NapasError, match="no 'twin'"):
        run_validation({}, tmp_path, None)
    with pytest.raises(NapasError, match="does not exist"):
        run_validation(cfg, tmp_path, tmp_path / "nope.pt")
    for seed in ("abc", -5, 1.5):
        with pytest.raises(NapasError, match="run_validation: seed must be a whole number >= 0"):
            run_validation(OmegaConf.merge(cfg, {"seed": seed}), tmp_path, None)
    with pytest.raises(NapasError, match=r"^sim: speed_sweep\[1\] \[m/s\] must be positive"):
        run_validation(OmegaConf.merge(cfg, {"sim": {"speed_sweep": [0.01, -1.0]}}), tmp_path, None)


def test_config_composes_and_switches_loop_effects(tmp_path):
    """conf/simulate.yaml as the script composes it; loop effects are twin effects."""
    from hydra import compose, initialize_config_dir

    overrides = [
        "trajectory.waypoints=[[0.02,0.02],[0.02,0.03]]",
        "trajectory.vmax=0.02",
        "trajectory.dwell=0",
        "trajectory.lead_out=0.2",
        "twin.effects.gain_error.enabled=true",
    ]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="simulate", overrides=overrides)
    assert cfg.predictor is None and cfg.control.bandwidth_hz == 9.5
    assert {"eddy_damping", "sensor_periodic_error"} <= set(cfg.twin.effects)
    metrics = run_validation(cfg, tmp_path, None, verbose=False)
    assert metrics["gp_ran"] is False and metrics["enabled_loop_effects"] == ["gain_error"]
    assert metrics["l2cv_none"] is None  # this short move never reaches constant velocity
    json.loads((tmp_path / "metrics.json").read_text())  # strict JSON: no NaN


def test_script_bad_input_exits_2(tmp_path, monkeypatch, capsys):
    """scripts/simulate.py in-process (a subprocess costs ~30 s of imports on a busy host)."""
    import runpy

    monkeypatch.setattr(
        sys,
        "argv",
        [
            "simulate.py",
            f"out_dir={tmp_path}",
            f"hydra.run.dir={tmp_path}",
            "trajectory.vmax=-0.01",
        ],
    )
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_path(str(ROOT / "scripts" / "simulate.py"), run_name="__main__")
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "error: trajectory.vmax must be a positive number, got -0.01"
    )


def test_config_section_names_where_a_bad_key_sits():
    cfg = OmegaConf.create({"train": {"vmax": 0.05, "speed": 1.0}})
    with pytest.raises(
        NapasError, match=r"^gap_demo.trajectories.train: unknown key\(s\) \['speed'\]"
    ):
        config_section(cfg, "train", TrajectoryConfig, "gap_demo.trajectories.train")
    assert config_section(cfg, "missing", TrajectoryConfig) == TrajectoryConfig()
