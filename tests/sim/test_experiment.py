"""Tests of the closed-loop validation experiment (napas_gpt.sim.experiment, scripts/simulate.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from sim_helpers import SHORT

from napas_gpt.data.log import load_log
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import CompensationSpec
from napas_gpt.export.pipeline import export_all
from napas_gpt.sim.compensation import eddy_terms
from napas_gpt.sim.config import ControlConfig, TrajectoryConfig
from napas_gpt.sim.experiment import (
    build_controller,
    build_trajectory,
    config_section,
    fly_compensated,
    run_validation,
    simulate_logs,
    validation_table,
)
from napas_gpt.testing import carrier_spec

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


def test_simulate_logs_switches_only_the_named_loop_effect(cfg):
    """The "real" plant of a gap diagnosis: the same seed with and without eddy damping."""
    with_loop = cfg  # the twin config lists the loop effects, all off
    trajectories = {
        "a": TrajectoryConfig(**SHORT),
        "b": TrajectoryConfig(**{**SHORT, "waypoints": [[0.05, 0.05], [0.03, 0.05]]}),
    }
    plain = simulate_logs(with_loop, trajectories, None, seed=3)
    eddy = simulate_logs(with_loop, trajectories, None, loop_effects=["eddy_damping"], seed=3)
    assert list(plain) == ["a", "b"] and plain["a"].ref.shape[1] == 6
    assert with_loop.twin.effects.eddy_damping.enabled is False  # the caller's config untouched
    for name in trajectories:
        # Drag F_xy = -c v_xy (20 N s/m): the x-y feedback takes it over while moving.
        speed = np.hypot(*np.gradient(eddy[name].ref[:, :2], eddy[name].t, axis=0).T)
        moving = speed > 5e-3
        assert moving.sum() > 100
        drag = np.hypot(*(eddy[name].f_fb - plain[name].f_fb)[moving, :2].T)
        assert 0.1 < np.median(drag) < 0.3  # 20 N s/m x 10 mm/s = 0.2 N
        np.testing.assert_array_equal(eddy[name].q_cm, plain[name].q_cm)  # same realisation
    assert not np.array_equal(plain["a"].q_cm[0], plain["b"].q_cm[0])  # own realisations
    with pytest.raises(NapasError, match="twin.effects has no 'no_such_effect'"):
        simulate_logs(with_loop, trajectories, None, loop_effects=["no_such_effect"])


def test_config_section_names_where_a_bad_key_sits():
    cfg = OmegaConf.create({"train": {"vmax": 0.05, "speed": 1.0}})
    with pytest.raises(
        NapasError, match=r"^gap_demo.trajectories.train: unknown key\(s\) \['speed'\]"
    ):
        config_section(cfg, "train", TrajectoryConfig, "gap_demo.trajectories.train")
    assert config_section(cfg, "missing", TrajectoryConfig) == TrajectoryConfig()


def test_fly_compensated_flies_only_the_variants_asked(cfg, tmp_path):
    """The shared noise does not depend on the batch: comp and oracle flown alone give the
    numbers of the four-run flight (so a validation's none and gp need not be flown again);
    an unknown variant is refused in one line."""
    comp = CompensationSpec(
        eddy_terms({"x": 20.0, "y": 20.0}, 0.0),
        ref_low=np.full(24, -1.0),
        ref_high=np.full(24, 1.0),
        clamp=np.full(6, 10.0),
    )
    gp = export_all(carrier_spec(), tmp_path / "gp", formats=["torchscript"], n_check=50)
    with_comp = export_all(carrier_spec(comp), tmp_path / "c", formats=["torchscript"], n_check=50)
    traj = TrajectoryConfig(**SHORT)
    args = (cfg, traj, gp["torchscript"], with_comp["torchscript"])
    full = fly_compensated(*args, loop_effects=["eddy_damping"], seed=2)
    part = fly_compensated(
        *args, loop_effects=["eddy_damping"], seed=2, variants=("oracle", "comp")
    )
    for key in ("l2_comp", "l2_oracle", "l2_x_comp", "linf_oracle"):
        assert part[key] == full[key]
    assert "l2_none" not in part and "reduction_l2_comp_pct" not in part
    assert full["l2_x_comp"] < full["l2_x_gp"]  # the drag compensation acts on x
    with pytest.raises(NapasError, match="fly_compensated: variants"):
        fly_compensated(*args, variants=("nope",))
