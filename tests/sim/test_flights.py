"""napas_gpt.sim.flights: logs of the "real" twin with named loop effects on, and the compensated
flights (only the variants asked, on shared noise)."""

from __future__ import annotations

import numpy as np
import pytest
from sim_helpers import SHORT

from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import CompensationSpec
from napas_gpt.export.pipeline import export_all
from napas_gpt.sim.compensation import eddy_terms
from napas_gpt.sim.config import TrajectoryConfig
from napas_gpt.sim.flights import _aliasing, fly_compensated, simulate_logs
from napas_gpt.testing import carrier_spec
from napas_gpt.twin.loop_effects import SensorPeriodicError


@pytest.fixture(scope="module")
def cfg(short_cfg):
    return short_cfg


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


def test_a_periodic_sensor_error_is_placed_against_the_nyquist_frequency():
    """316.4 nm passed at 2.3 mm/s is 7.27 kHz: above the 1 kHz Nyquist frequency of a
    2 kHz loop whenever the stage moves at that speed (here half the samples; the other
    half at 0.1 mm/s is 316 Hz); a stage at rest gives nothing to compare."""
    ref = np.zeros((400, 24))
    ref[:200, 6 + 1] = 2.3e-3  # y velocity [m/s]
    ref[200:, 6 + 1] = -1e-4
    out = _aliasing(SensorPeriodicError(), ref, 2000.0)
    assert out["nyquist_hz"] == 1000.0 and out["above_nyquist_share"] == 0.5
    assert np.median(np.r_[np.full(200, 2.3e-3), np.full(200, 1e-4)]) / 316.4e-9 == (
        pytest.approx(out["error_frequency_hz"])
    )
    assert _aliasing(SensorPeriodicError(), np.zeros((10, 24)), 2000.0) == {}
